"""LeRobot v3.0 names shared by `dlo-data export --format lerobot` and `dlo-data ingest`.

One module so that the exporter (above the store) and the LeRobot reader of ingest (a producer)
agree on the layout and on the feature names without either importing the other. The layout is
LeRobot's own (`datasets/utils.py` constants); the feature names are what dlo-data writes.
"""

from __future__ import annotations

from typing import Any

from dlo_data.schema import HANDS

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
IS_REAL = "dlo.is_real"  # bool feature: real episode (else simulated); ingest reads it back
# LeRobot hands a float64 scalar feature out as float32 (`torch.tensor` of a Python float), so
# absolute Unix times in `dlo.timestamp` collapsed; the same time as int64 nanoseconds survives.
TIMESTAMP_NS = "dlo.timestamp_ns"
# The same clock float32-safe: seconds since the episode's first state (at 1,000 s of episode a
# float32 still resolves 61 us), and the episode's first state as int64 nanoseconds, so
# `episode_start_ns / 1e9 + episode_time` is the absolute time of a frame in a LeRobot batch.
EPISODE_TIME = "dlo.episode_time"
EPISODE_START_NS = "dlo.episode_start_ns"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STATE_NAMES = [f"s{i:02d}_{c}" for i in range(70) for c in "xyz"]
ACTION_NAMES = [f"{h}_{k}" for h in HANDS for k in ("active", "index", "dx", "dy")]

FEATURES: dict[str, dict[str, Any]] = {
    "observation.state": {"dtype": "float32", "shape": [210], "names": STATE_NAMES},
    "action": {"dtype": "float32", "shape": [8], "names": ACTION_NAMES},
    "next.done": {"dtype": "bool", "shape": [1], "names": None},
    "dlo.episode_id": {"dtype": "int64", "shape": [1], "names": None},
    "dlo.timestamp": {"dtype": "float64", "shape": [1], "names": None},
    "dlo.timestamp_ns": {"dtype": "int64", "shape": [1], "names": None},
    "dlo.episode_time": {"dtype": "float32", "shape": [1], "names": None},
    "dlo.episode_start_ns": {"dtype": "int64", "shape": [1], "names": None},
    "dlo.is_real": {"dtype": "bool", "shape": [1], "names": None},
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

# Units, shapes and frames of the features, as Parquet field metadata of the data files (and the
# file key `dlo_data.fields`, as dlo-data shards carry them): a pandas / duckdb / polars user of
# the export sees that `observation.state` is metres, flat (70, 3), in the table frame.
FIELD_FACTS: dict[str, dict[str, Any]] = {
    "observation.state": {"unit": "m", "shape": [70, 3], "frame": "table",
                          "layout": "flat row-major, reshape to (70, 3): (point, xyz)"},
    "action": {"shape": [2, 4], "frame": "table",
               "layout": "per hand (left, right): active (0/1), index (point), dx (m), dy (m)"},
    "dlo.timestamp": {"unit": "s", "description": "the dlo-data timestamp (float64; LeRobot "
                      "hands it out as float32: use dlo.timestamp_ns or dlo.episode_time)"},
    "dlo.timestamp_ns": {"unit": "ns", "description": "the dlo-data timestamp, int64 exact"},
    "dlo.episode_time": {"unit": "s", "description": "time since the episode's first state"},
    "dlo.episode_start_ns": {"unit": "ns",
                             "description": "the episode's first state's dlo-data timestamp"},
    "timestamp": {"unit": "s", "description": "frame_index / fps (one frame per dlo-data step)"},
}
