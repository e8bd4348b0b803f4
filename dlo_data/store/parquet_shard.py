"""Parquet shards: zstd, one row group per block of whole episodes, schema version in the footer.

Row groups never split an episode, so a reader can fetch one row group (also by byte range
over the network) and get complete episodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dlo_data.errors import DatasetCorruptError, SchemaVersionError
from dlo_data.schema import check_readable
from dlo_data.store.checksums import (
    ROW_GROUP_KEY,
    HashingSink,
    ShardBytes,
    check_footer_of,
    encode_spans,
    recorded_spans,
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


def open_parquet_shard(path: Path, *, footer_crc32: int | None = None) -> pq.ParquetFile:
    """Open a shard, turning a bad footer into the project's error.

    With `footer_crc32` (from the manifest) the footer bytes are checked first, so nothing a
    corrupted footer says (offsets, types, checksums) is believed.
    """
    if footer_crc32 is not None:
        check_footer_of(path, footer_crc32)
    try:
        return pq.ParquetFile(path, memory_map=True)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DatasetCorruptError(f"unreadable Parquet file ({exc})", file=str(path)) from exc


VERSION_KEY = b"dlo_data.schema_version"


class ShardOpenError(DatasetCorruptError):
    """A shard's footer cannot be trusted; `rule` names the check `validate` reports it under."""

    def __init__(self, rule: str, message: str, *, file: str | None = None) -> None:
        super().__init__(message, file=file)
        self.rule = rule


def footer_schema_version(metadata: dict[bytes, bytes] | None) -> str:
    """The schema version a footer's key-value metadata records ("?" when there is none)."""
    return (metadata or {}).get(VERSION_KEY, b"").decode() or "?"


def check_footer_version(metadata: dict[bytes, bytes] | None, *, file: str | None) -> None:
    """Raise `SchemaVersionError` unless this installation reads the footer's schema version."""
    check_readable(footer_schema_version(metadata), file=file)


def _column_type_problem(schema: pa.Schema) -> str:
    """A column the transition schema knows stored with another type (a damaged footer read
    without its CRC-32 turned `left_delta` into a struct, then decoding crashed)."""
    from dlo_data.schema import current_schema

    want = current_schema().arrow()
    for f in schema:
        i = want.get_field_index(f.name)
        if i >= 0 and not f.type.equals(want.field(i).type):
            return f"column {f.name!r} is {f.type}, the schema says {want.field(i).type}"
    return ""


def open_checked_shard(path: Path, *, footer_crc32: int | None = None,
                       name: str | None = None) -> pq.ParquetFile:
    """The one checked open every reader of a shard uses: footer CRC-32, footer, schema version.

    With `footer_crc32` (from the manifest) the footer bytes are checked before anything they
    say is believed. Raises `ShardOpenError` (rule "parquet_footer_crc32" or "parquet_footer")
    or `SchemaVersionError`, naming `name` (default: the path).
    """
    file = name or str(path)
    if footer_crc32 is not None:
        try:
            check_footer_of(path, footer_crc32)
        except SchemaVersionError:
            raise
        except DatasetCorruptError as exc:
            raise ShardOpenError("parquet_footer_crc32", exc.reason, file=file) from exc
    try:
        pf = pq.ParquetFile(path, memory_map=True)
        schema = pf.schema_arrow
    except (pa.ArrowException, OSError, ValueError, KeyError, IndexError) as exc:
        # ValueError: a damaged footer also gives UnicodeDecodeError (a column name that is
        # no longer UTF-8) when the manifest has no footer CRC-32 to catch it first
        raise ShardOpenError("parquet_footer", f"unreadable Parquet footer ({exc})",
                             file=file) from exc
    wrong = _column_type_problem(schema)
    if wrong:
        raise ShardOpenError("parquet_footer", f"footer damaged or not a dlo-data shard: {wrong}",
                             file=file)
    check_footer_version(pf.schema_arrow.metadata, file=file)
    return pf


def read_row_groups(
    path: Path, columns: Sequence[str] | None = None, *, footer_crc32: int | None = None
) -> list[pa.Table]:
    """Every row group as its own table (one chunk per column), so views stay zero-copy.

    Each row group's bytes are checked against the footer's CRC-32 before it is decoded (shards
    written without checksums are decoded unchecked); see `dlo_data.store.checksums`.
    """
    pf = open_parquet_shard(path, footer_crc32=footer_crc32)
    checker = GroupChecker(pf, path, footer_crc32=footer_crc32)
    try:
        out = []
        for i in range(pf.num_row_groups):
            checker.check(i)
            out.append(pf.read_row_group(i, columns=columns))
        return out
    except (pa.ArrowInvalid, OSError) as exc:
        raise DatasetCorruptError(f"cannot decode Parquet data ({exc})", file=str(path)) from exc
    finally:
        checker.close()


class GroupChecker:
    """Checks row groups of one opened shard against the CRC-32s its footer records."""

    def __init__(self, pf: pq.ParquetFile, path: Path, *, footer_crc32: int | None) -> None:
        self.path = path
        self.spans = recorded_spans(pf, path)
        if self.spans is None and footer_crc32 is not None:
            raise DatasetCorruptError("the manifest says this shard carries row-group checksums "
                                      "but its footer has none (stripped or replaced)",
                                      file=str(path))
        self._bytes: ShardBytes | None = None

    def check(self, g: int) -> None:
        if self.spans is None:
            return
        if self._bytes is None:
            self._bytes = ShardBytes(self.path)
        self._bytes.check_group(g, self.spans[g])

    def close(self) -> None:
        if self._bytes is not None:
            self._bytes.close()
            self._bytes = None
