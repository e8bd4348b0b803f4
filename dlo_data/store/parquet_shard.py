"""Parquet shards written: zstd, one row group per block of whole episodes, schema version and
row-group CRC-32s in the footer.

Row groups never split an episode, so a reader can fetch one row group (also by byte range
over the network) and get complete episodes. Shards are read through
`dlo_data.store.shard_reader.ShardReader`, the one checked open.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dlo_data.store.checksums import ROW_GROUP_KEY, HashingSink, encode_spans
from dlo_data.store.shard_reader import (
    VERSION_KEY,
    GroupChecker,
    ShardOpenError,
    check_footer_version,
    footer_schema_version,
)

# Float columns compress better with byte_stream_split (156 MB -> 138 MB per 168 MB:
# docs/findings.md, 'Float compression').
_BSS_COLUMNS = ("state", "timestamp")


def write_parquet_shard(
    table: pa.Table,
    path: Path,
    row_group_bounds: Sequence[int],
    extra_meta: dict[str, str],
    *,
    checksums: bool = True,
) -> int | None:
    """Write `table` to `path`; `row_group_bounds` are the row offsets where row groups start.

    With `checksums` (the default) each row group's byte span is checksummed as it is written; the
    CRC-32s go into the footer; returns the footer's CRC-32 for the manifest (None without).
    Parquet's own CRC32 page checksums are written too, for other readers that verify them.
    """
    meta = dict(table.schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in extra_meta.items()})
    table = table.replace_schema_metadata(meta)
    bss = [c for c in table.column_names if c in _BSS_COLUMNS]
    with open(path, "wb") as f:
        sink = HashingSink(f)
        with pq.ParquetWriter(
            sink,
            table.schema,
            compression="zstd",
            compression_level=3,
            use_byte_stream_split=bss,
            write_statistics=["episode_id", "step"],
            write_page_checksum=checksums,
        ) as writer:
            bounds = list(row_group_bounds) + [table.num_rows]
            for start, stop in zip(bounds[:-1], bounds[1:]):
                if stop > start:
                    writer.write_table(table.slice(start, stop - start),
                                       row_group_size=stop - start)
                    sink.mark()
            if checksums:
                writer.add_key_value_metadata({ROW_GROUP_KEY: encode_spans(sink.spans)})
    return sink.tail().crc32 if checksums else None


# Reading lives in `dlo_data.store.shard_reader` (`ShardReader`); these names stay importable
# from here for code written against the older module.
__all__ = ["GroupChecker", "ShardOpenError", "VERSION_KEY", "check_footer_version",
           "footer_schema_version", "write_parquet_shard"]
