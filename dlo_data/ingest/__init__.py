"""Ingest: real recordings of one layout each -> the same episode records -> the store.

Layouts (`--format`): `tuples` (the rig's tuple_*.npz), `rgbd` (colour + 16-bit depth PNG
folders with camera.json), `aloha-hdf5`, `lerobot` (v3) and `rosbag` (ROS 2, MCAP). Frame layouts
go through perception (`dlo_data.ingest.perceive_frames`, the one module that calls
`dlo_data.perception`); tuple folders already hold states. Arrays already in memory go in by
`from_arrays(out, states, active=..., index=..., delta=...)` (`dlo_data.ingest.arrays`).
Hand A / `left` is hand 0, B / `right` hand 1. See docs/ingest.md for what each layout must contain.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = ["FORMATS", "IngestError", "IngestSummary", "from_arrays", "ingest"]

_LAZY = {
    "FORMATS": ("dlo_data.ingest.formats", "FORMATS"),
    "IngestError": ("dlo_data.ingest.errors", "IngestError"),
    "IngestSummary": ("dlo_data.ingest.pipeline", "IngestSummary"),
    "ingest": ("dlo_data.ingest.pipeline", "ingest"),
    "from_arrays": ("dlo_data.ingest.arrays", "from_arrays"),
}

if TYPE_CHECKING:  # pragma: no cover
    from dlo_data.ingest.arrays import from_arrays
    from dlo_data.ingest.errors import IngestError
    from dlo_data.ingest.formats import FORMATS
    from dlo_data.ingest.pipeline import IngestSummary, ingest


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'dlo_data.ingest' has no attribute {name!r}")
