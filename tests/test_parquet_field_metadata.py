"""Units, frame and shapes ride in the Parquet files (issue 35 item 8): a pandas / duckdb /
polars user could not tell that `state` is metres, flat (70, 3), in the table frame."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from dlo_data.schema import FIELDS_KEY, current_schema
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode


def _shard(tmp_path: Path) -> Path:
    with DatasetWriter(tmp_path / "ds", source={"kind": "sim"}, write_mcap=False) as w:
        w.add(random_episode(0, 3, seed=1))
    return next((tmp_path / "ds").rglob("*.parquet"))


def test_each_field_carries_unit_shape_and_frame(tmp_path: Path) -> None:
    schema = pq.read_schema(_shard(tmp_path))
    state = schema.field("state").metadata
    assert state[b"unit"] == b"m" and json.loads(state[b"shape"]) == [70, 3]
    assert state[b"frame"] == b"table" and b"reshape to (70, 3)" in state[b"layout"]
    assert schema.field("left_delta").metadata[b"frame"] == b"table"
    assert schema.field("timestamp").metadata[b"unit"] == b"s"
    assert b"unit" not in schema.field("left_index").metadata
    assert schema.field("episode_id").metadata[b"description"]


def test_the_file_metadata_names_them_for_readers_without_field_metadata(tmp_path: Path) -> None:
    kv = pq.read_metadata(_shard(tmp_path)).metadata  # what duckdb / polars show of a file
    doc = json.loads(kv[FIELDS_KEY.encode()])
    assert doc["state"] == {"unit": "m", "shape": [70, 3], "frame": "table",
                            "layout": "flat row-major, reshape to (70, 3): (point, xyz)"}
    assert doc["timestamp"] == {"unit": "s"}
    assert set(doc) <= set(current_schema().names)
    assert kv[b"dlo_data.schema_version"] == current_schema().version.encode()
