"""The shared row-group cache: rows across group boundaries, the LRU bound, clear errors."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dlo_data.errors import DatasetCorruptError
from dlo_data.store.row_groups import RowGroupCache


@pytest.fixture
def shard(tmp_path: Path) -> Path:
    path = tmp_path / "s.parquet"
    pq.write_table(pa.table({"x": list(range(100))}), path, row_group_size=10)
    return path


def test_rows_span_row_groups_and_memory_stays_bounded(shard: Path) -> None:
    decoded: list[int] = []

    def convert(t: pa.Table, first: int) -> pa.Table:
        decoded.append(first)
        return t

    cache = RowGroupCache(convert, keep=2)
    assert cache.starts(shard) == list(range(0, 101, 10))
    assert cache.rows(shard, 7, 6).column("x").to_pylist() == list(range(7, 13))
    assert cache.rows(shard, 95, 5).column("x").to_pylist() == list(range(95, 100))
    assert len(cache) == 2 and decoded == [0, 10, 90]
    cache.rows(shard, 92, 1)  # still cached: no decode
    assert decoded == [0, 10, 90]


def test_rows_past_the_end_name_the_file(shard: Path) -> None:
    cache = RowGroupCache(lambda t, _f: t)
    with pytest.raises(DatasetCorruptError, match="beyond the shard") as e:
        cache.rows(shard, 98, 5)
    assert str(shard) in str(e.value)
    bad = shard.with_name("bad.parquet")
    bad.write_bytes(b"not parquet")
    with pytest.raises(DatasetCorruptError, match="unreadable Parquet"):
        cache.starts(bad)
