"""Dataset releases: splits, Hugging Face layout, card, checksums, verify and push.

`build_release(sources, out)` combines dataset folders into a release; `verify_release(rel)`
checks one. Submodules import their heavy dependencies (matplotlib, yaml, huggingface_hub)
only when called, so importing this package stays light.
"""

from __future__ import annotations

from typing import Any

__all__ = ["build_release", "ReleaseOptions", "verify_release", "push_release", "plan_splits"]

_WHERE = {
    "build_release": "build", "ReleaseOptions": "build", "verify_release": "verify",
    "push_release": "push", "plan_splits": "splits",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"dlo_data.release.{_WHERE[name]}"), name)
    raise AttributeError(name)
