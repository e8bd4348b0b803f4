"""dlo-data: dataset toolkit for learned rope (deformable linear object) dynamics.

`import dlo_data` is light: it needs numpy and pyarrow only. Newton/Warp (generation) and OpenCV
(perception) load lazily inside `dlo_data.sim` and `dlo_data.perception` when first used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = [
    "ActionRules",
    "DatasetWriter",
    "DloDataError",
    "EpisodeRecord",
    "open_dataset",
    "__version__",
]

_LAZY = {
    "ActionRules": ("dlo_data.records", "ActionRules"),
    "EpisodeRecord": ("dlo_data.records", "EpisodeRecord"),
    "DloDataError": ("dlo_data.errors", "DloDataError"),
    "DatasetWriter": ("dlo_data.store.writer", "DatasetWriter"),
    "open_dataset": ("dlo_data.opener", "open_dataset"),
}

if TYPE_CHECKING:  # pragma: no cover
    from dlo_data.errors import DloDataError
    from dlo_data.opener import open_dataset
    from dlo_data.records import ActionRules, EpisodeRecord
    from dlo_data.store.writer import DatasetWriter


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dlo_data' has no attribute {name!r}")
