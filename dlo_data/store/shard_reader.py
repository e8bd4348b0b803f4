"""The one way to open a Parquet shard for reading: `ShardReader`.

Every reader of a dataset shard (the block sources behind `open_dataset`, the row-group cache,
the torch column cache, `validate`, `verify`, the release builder) opens it here, so the checks
are made once per open and in one order:

1. the footer's bytes against the CRC-32 the manifest records (when it records one), before
   anything the footer says (offsets, types, checksums) is believed;
2. the footer parsed; the columns the transition schema knows stored with its types;
3. the schema version in the footer readable by this installation;

then every row group read is checked against the CRC-32 its footer records before it is
decoded (`dlo_data.store.checksums`), optionally only some `columns=`. An open fault is one
`ShardOpenError` (its `rule` names the check `validate` reports it under) or a
`SchemaVersionError`; a row group that fails its check or cannot be decoded is a
`DatasetCorruptError`; corrupt bytes are never returned as data.

Before this, three functions opened shards with different errors, and the default path checked
one footer three times (issue 32).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dlo_data.errors import DatasetCorruptError
from dlo_data.schema import check_readable
from dlo_data.store.checksums import ShardBytes, Span, check_footer_of, recorded_spans

VERSION_KEY = b"dlo_data.schema_version"


class ShardOpenError(DatasetCorruptError):
    """A shard's footer cannot be trusted; `rule` names the check `validate` reports it under
    ("parquet_footer_crc32" or "parquet_footer")."""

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


def check_footer_schema(schema: pa.Schema, *, file: str | None) -> None:
    """A parsed footer as this installation reads it: each column the transition schema knows
    of its type (else `ShardOpenError`, rule "parquet_footer"), a readable schema version (else
    `SchemaVersionError`). Every open makes this check: `ShardReader`, and the remote
    byte-range reader (`dlo_data.remote.rowgroups`), which parses a footer it fetched."""
    wrong = _column_type_problem(schema)
    if wrong:
        raise ShardOpenError("parquet_footer", f"footer damaged or not a dlo-data shard: {wrong}",
                             file=file)
    check_footer_version(schema.metadata, file=file)


class GroupChecker:
    """Checks row groups of one opened shard against the CRC-32s its footer records.

    A shard whose manifest entry records a footer CRC-32 but whose footer lists no row-group
    CRC-32s was stripped or replaced: corrupt, never read as an old file.
    """

    def __init__(self, pf: pq.ParquetFile, path: Path, *, footer_crc32: int | None) -> None:
        self.path = path
        self.spans: list[Span] | None = recorded_spans(pf, path)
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


class ShardReader:
    """One Parquet shard opened once and checked (module doc); its row groups read checked.

    `footer_crc32` is the manifest's (None for shards written before read checksums, or where
    the caller checks the footer itself with `check_footer`). `name` is how errors name the
    file (default its path). `schema=False` opens any Parquet file: footer and row-group
    CRC-32s as recorded, no transition-schema checks (column types, schema version).
    Not thread-safe; `close()` (or `with`) releases the file.
    """

    def __init__(self, path: str | Path, *, footer_crc32: int | None = None,
                 name: str | None = None, schema: bool = True) -> None:
        self.path = Path(path)
        self.name = name or str(path)
        self.footer_crc32: int | None = None
        if footer_crc32 is not None:
            self._check_footer(footer_crc32, rule="parquet_footer_crc32")
        try:
            self.file = pq.ParquetFile(self.path, memory_map=True)
            arrow_schema = self.file.schema_arrow
        except (pa.ArrowException, OSError, ValueError, KeyError, IndexError) as exc:
            # ValueError: a damaged footer also gives UnicodeDecodeError (a column name that is
            # no longer UTF-8) when the manifest has no footer CRC-32 to catch it first
            raise ShardOpenError("parquet_footer", f"unreadable Parquet footer ({exc})",
                                 file=self.name) from exc
        if schema:
            check_footer_schema(arrow_schema, file=self.name)
        self._checker: GroupChecker | None = None
        self._starts: list[int] | None = None

    def _check_footer(self, crc32: int, *, rule: str | None) -> None:
        """The footer's bytes against `crc32`; a mismatch is a `ShardOpenError` under `rule`
        (None: the checksum module's own `DatasetCorruptError`)."""
        try:
            check_footer_of(self.path, crc32)
        except DatasetCorruptError as exc:
            if rule is None:
                raise
            raise ShardOpenError(rule, exc.reason, file=self.name) from exc
        except OSError as exc:  # missing or unreadable: one line, not a traceback
            raise ShardOpenError("parquet_footer", f"cannot read the shard "
                                 f"({exc.strerror or exc})", file=self.name) from exc
        self.footer_crc32 = crc32

    def check_footer(self, crc32: int | None) -> None:
        """Check the footer against the manifest's CRC-32 after an open without it (`validate`
        reports an unreadable footer under its own rule first); from then on the footer must
        list row-group CRC-32s. Raises `DatasetCorruptError`; None does nothing."""
        if crc32 is not None and self.footer_crc32 is None:
            self._check_footer(crc32, rule=None)
            if self._checker is not None:  # made before the manifest's word: judge again
                self._checker.close()
                self._checker = None

    # -- the footer -------------------------------------------------------------------------
    @property
    def metadata(self) -> pq.FileMetaData:
        return self.file.metadata

    @property
    def schema_arrow(self) -> pa.Schema:
        return self.file.schema_arrow

    @property
    def num_rows(self) -> int:
        return int(self.file.metadata.num_rows)

    @property
    def num_row_groups(self) -> int:
        return int(self.file.metadata.num_row_groups)

    @property
    def starts(self) -> list[int]:
        """First row of each row group, then the shard's row count."""
        if self._starts is None:
            md, starts = self.file.metadata, [0]
            for i in range(md.num_row_groups):
                starts.append(starts[-1] + md.row_group(i).num_rows)
            self._starts = starts
        return self._starts

    # -- row groups -------------------------------------------------------------------------
    def read_group(self, g: int, columns: Sequence[str] | None = None) -> pa.Table:
        """Row group `g` (one chunk per column, so views stay zero-copy), its bytes checked
        against the footer's CRC-32 first (shards written without checksums: unchecked)."""
        if self._checker is None:
            self._checker = GroupChecker(self.file, self.path, footer_crc32=self.footer_crc32)
        self._checker.check(g)
        try:
            return self.file.read_row_group(g, columns=columns)
        except (pa.ArrowInvalid, OSError) as exc:
            raise DatasetCorruptError(f"cannot decode row group {g} ({exc})",
                                      file=self.name) from exc

    def iter_groups(self, columns: Sequence[str] | None = None) -> Iterator[pa.Table]:
        """Every row group in order, each checked then decoded (one at a time in memory)."""
        for g in range(self.num_row_groups):
            yield self.read_group(g, columns)

    def read_groups(self, columns: Sequence[str] | None = None) -> list[pa.Table]:
        """Every row group as its own table."""
        return list(self.iter_groups(columns))

    def close(self) -> None:
        if self._checker is not None:
            self._checker.close()
            self._checker = None
        self.file.close()

    def __enter__(self) -> ShardReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ShardReader({self.name!r})"
