"""The registry of recording layouts: name -> reader module, imported only when used."""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

from dlo_data.ingest.errors import IngestError

READERS: dict[str, str] = {
    "tuples": "dlo_data.ingest.tuples",
    "rgbd": "dlo_data.ingest.rgbd",
    "aloha-hdf5": "dlo_data.ingest.aloha_hdf5",
    "lerobot": "dlo_data.ingest.lerobot",
    "rosbag": "dlo_data.ingest.rosbag",
    "states": "dlo_data.ingest.states",
}
FORMATS = tuple(READERS)
DESCRIPTIONS: dict[str, str] = {
    "tuples": "folders of tuple_*.npz (the rig's collect_* runs)",
    "rgbd": "episode folders with camera.json, colour + 16-bit depth images and actions",
    "aloha-hdf5": "ALOHA/ACT episode_*.hdf5 files",
    "lerobot": "a LeRobot v3 folder with meta/info.json",
    "rosbag": "ROS 2 bag folders (metadata.yaml + .mcap)",
    "states": "files of state arrays (T+1, N, 3) + actions: .npz/.npy/.h5 (pass --format states)",
}


def reader(fmt: str) -> ModuleType:
    """The reader module of a format; an unknown name lists the known ones."""
    if fmt not in READERS:
        raise IngestError(
            f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)} (or auto)",
            reason="unknown_layout",
        )
    return importlib.import_module(READERS[fmt])


def detect_format(src: Path) -> str:
    """The one layout SRC looks like; an unrecognised or empty folder is a clear error."""
    if not src.exists():
        raise IngestError("no such file or folder", file=str(src), reason="missing")
    if src.is_dir() and next(src.iterdir(), None) is None:
        raise IngestError("the folder is empty: no recordings to ingest", file=str(src),
                          reason="empty")
    hits = [f for f in FORMATS if _safe_detect(f, src)]
    if len(hits) == 1:
        return hits[0]
    known = "; ".join(f"{f}: {d}" for f, d in DESCRIPTIONS.items())
    if not hits:
        raise IngestError(f"unknown layout: matches no known recording format ({known})",
                          file=str(src), reason="unknown_layout")
    raise IngestError(f"ambiguous layout: looks like {', '.join(hits)}; pass --format",
                      file=str(src), reason="unknown_layout")


def _safe_detect(fmt: str, src: Path) -> bool:
    try:
        return bool(reader(fmt).detect(src))
    except ImportError:  # a reader whose optional dependency is missing detects nothing
        return False
