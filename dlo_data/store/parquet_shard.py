"""Parquet shards: zstd, one row group per block of whole episodes, schema version in the footer.

Row groups never split an episode, so a reader can fetch one row group (also by byte range
over the network) and get complete episodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dlo_data.errors import DatasetCorruptError

# Float columns compress better with byte_stream_split (156 MB -> 138 MB per 168 MB:
# docs/findings.md, 'Float compression').
_BSS_COLUMNS = ("state", "timestamp")


def write_parquet_shard(
    table: pa.Table, path: Path, row_group_bounds: Sequence[int], extra_meta: dict[str, str]
) -> None:
    """Write `table` to `path`; `row_group_bounds` are the row offsets where row groups start."""
    meta = dict(table.schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in extra_meta.items()})
    table = table.replace_schema_metadata(meta)
    bss = [c for c in table.column_names if c in _BSS_COLUMNS]
    with pq.ParquetWriter(
        path,
        table.schema,
        compression="zstd",
        compression_level=3,
        use_byte_stream_split=bss,
        write_statistics=["episode_id", "step"],
    ) as writer:
        bounds = list(row_group_bounds) + [table.num_rows]
        for start, stop in zip(bounds[:-1], bounds[1:]):
            if stop > start:
                writer.write_table(table.slice(start, stop - start), row_group_size=stop - start)


def open_parquet_shard(path: Path) -> pq.ParquetFile:
    """Open a shard, turning a bad footer into the project's error."""
    try:
        return pq.ParquetFile(path, memory_map=True)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DatasetCorruptError(f"unreadable Parquet file ({exc})", file=str(path)) from exc


def read_row_groups(path: Path, columns: Sequence[str] | None = None) -> list[pa.Table]:
    """Every row group as its own table (one chunk per column), so views stay zero-copy."""
    pf = open_parquet_shard(path)
    try:
        return [pf.read_row_group(i, columns=columns) for i in range(pf.num_row_groups)]
    except (pa.ArrowInvalid, OSError) as exc:
        raise DatasetCorruptError(f"cannot decode Parquet data ({exc})", file=str(path)) from exc
