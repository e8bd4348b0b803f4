"""`dlo-data serve`: one lab machine holds the datasets; trainers and people reach them by HTTP.

`build_app(folders, token=...)` is the ASGI app (Starlette): a read-only JSON API, the shard
files with Range requests (so `open_dataset("http://host:8642/d/<id>")` works against it), an
OpenAPI description and a canvas viewer. `run(...)` serves it with uvicorn;
`BackgroundServer` runs it on a thread for tests and notebooks.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = ["BackgroundServer", "build_app", "run"]

if TYPE_CHECKING:  # pragma: no cover
    from dlo_data.serve.app import build_app
    from dlo_data.serve.runner import BackgroundServer, run


def __getattr__(name: str) -> Any:
    if name == "build_app":
        from dlo_data.serve.app import build_app

        return build_app
    if name in ("BackgroundServer", "run"):
        from dlo_data.serve import runner

        return getattr(runner, name)
    raise AttributeError(f"module 'dlo_data.serve' has no attribute {name!r}")
