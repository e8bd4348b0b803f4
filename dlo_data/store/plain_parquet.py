"""Plain Parquet files in another tool's layout (LeRobot's `data/` and `meta/` files).

They are not dlo-data shards (no manifest entry, no MCAP twin, no footer checksum), but the
store still writes them, so that every file the toolkit writes goes through one place with one
rule: written under a temporary name in its final folder, renamed only when complete, so a
crash never leaves a truncated file under a real name.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dlo_data.store.layout import TMP_PREFIX


def _tmp_name(path: Path) -> Path:
    return path.with_name(f"{TMP_PREFIX}{os.getpid()}-{path.name}")


def non_float_paths(schema: pa.Schema) -> list[str]:
    """Parquet column paths worth dictionary encoding: all but floating-point values (states,
    actions, times, stats), where pyarrow's default tries a dictionary, finds it too large and
    falls back, at about a third of the write time (measured: docs/full-scale.md)."""
    paths = []
    for f in schema:
        t, path = f.type, f.name
        if pa.types.is_list(t) or pa.types.is_fixed_size_list(t):
            t, path = t.value_type, f"{f.name}.list.element"
        if not pa.types.is_floating(t):
            paths.append(path)
    return paths


def write_plain_parquet(table: pa.Table, path: Path, *, compression: str = "snappy") -> None:
    """One whole table as one Parquet file at `path`, atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    pq.write_table(table, tmp, compression=compression)
    tmp.replace(path)


class RollingParquetFiles:
    """Parquet files of one path pattern, written one row group at a time.

    `write(table, path)` appends `table` as row group(s) of the file at `path`; moving on to
    another path closes the current file (written under a temporary name, renamed when
    complete). Nothing but the row group being written is held, whatever the dataset's size.
    """

    def __init__(self, *, compression: str = "snappy") -> None:
        self.compression = compression
        self.paths: list[Path] = []
        self._writer: pq.ParquetWriter | None = None
        self._tmp: Path | None = None

    def write(self, table: pa.Table, path: Path) -> None:
        if not self.paths or path != self.paths[-1]:
            self.close()
            path.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = _tmp_name(path)
            self._writer = pq.ParquetWriter(self._tmp, table.schema, compression=self.compression,
                                            use_dictionary=non_float_paths(table.schema))
            self.paths.append(path)
        assert self._writer is not None
        self._writer.write_table(table)

    def close(self) -> None:
        if self._writer is not None and self._tmp is not None:
            self._writer.close()
            self._tmp.replace(self.paths[-1])
        self._writer = self._tmp = None

    def abort(self) -> None:
        """Close the open file without publishing it (the caller removes its work folder)."""
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
        self._writer = self._tmp = None
