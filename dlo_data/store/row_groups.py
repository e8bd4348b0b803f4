"""Parquet row groups decoded on demand, the most recently used few kept: bounded memory.

Used wherever episodes are read one at a time from shards far larger than memory (the release
builder copying episodes, the data service answering episode requests; the remote byte-range
reader uses the `Lru` alone), instead of each place keeping its own offsets and LRU. Each group's
bytes are checked against the CRC-32 its shard's footer records before decoding; the footer
itself is checked when the dataset is opened (`open_dataset`, verify="fast").
"""

from __future__ import annotations

import bisect
from collections import OrderedDict
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import TYPE_CHECKING, Generic, TypeVar, cast

import pyarrow as pa
import pyarrow.parquet as pq

from dlo_data.errors import DatasetCorruptError

if TYPE_CHECKING:
    from dlo_data.store.parquet_shard import GroupChecker

T = TypeVar("T")
K = TypeVar("K", bound=Hashable)


class Lru(Generic[K, T]):
    """The last `keep` values made by `get(key, make)`; older ones are dropped."""

    def __init__(self, keep: int) -> None:
        self.keep = keep
        self._items: OrderedDict[K, T] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: K, make: Callable[[], T]) -> T:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        item = self._items[key] = make()
        while len(self._items) > self.keep:
            self._items.popitem(last=False)
        return item


class RowGroupCache(Generic[T]):
    """Row group g of a file, as `convert(table, first_row)`; the last `keep` groups kept."""

    def __init__(self, convert: Callable[[pa.Table, int], T], keep: int = 4) -> None:
        self.convert = convert
        self._files: dict[Path, tuple[pq.ParquetFile, list[int], GroupChecker]] = {}
        self._groups: Lru[tuple[Path, int], T] = Lru(keep)

    def __len__(self) -> int:
        """How many decoded row groups are held now (at most `keep`)."""
        return len(self._groups)

    def starts(self, path: Path) -> list[int]:
        """First row of each row group of `path` (opened once), then its row count."""
        if path not in self._files:
            from dlo_data.store.parquet_shard import GroupChecker, open_parquet_shard

            pf = open_parquet_shard(path)
            starts = [0]
            for i in range(pf.metadata.num_row_groups):
                starts.append(starts[-1] + pf.metadata.row_group(i).num_rows)
            self._files[path] = (pf, starts, GroupChecker(pf, path, footer_crc32=None))
        return self._files[path][1]

    def group_of(self, path: Path, row: int) -> int:
        """Index of the row group holding `row`; a clear error when the file has no such row."""
        starts = self.starts(path)
        g = bisect.bisect_right(starts, row) - 1
        if not 0 <= g < len(starts) - 1:
            raise DatasetCorruptError(f"row {row} is beyond the shard's {starts[-1]} rows",
                                      file=str(path))
        return g

    def group(self, path: Path, g: int) -> T:
        """Row group `g`, decoded and converted once while it stays among the last `keep`."""
        return self._groups.get((path, g), lambda: self._decode(path, g))

    def _decode(self, path: Path, g: int) -> T:
        starts = self.starts(path)
        pf, _, checker = self._files[path]
        checker.check(g)  # the group's bytes against the footer's CRC-32, before decoding
        try:
            table = pf.read_row_group(g)
        except (pa.ArrowInvalid, OSError) as exc:
            raise DatasetCorruptError(f"cannot decode row group {g} ({exc})",
                                      file=str(path)) from exc
        return self.convert(table, starts[g])

    def rows(self, path: Path, row: int, rows: int) -> pa.Table:
        """Rows [row, row + rows) as one Arrow table, across row groups (needs convert = table)."""
        first, last = self.group_of(path, row), self.group_of(path, row + rows - 1)
        parts = cast("list[pa.Table]", [self.group(path, g) for g in range(first, last + 1)])
        t = parts[0] if len(parts) == 1 else pa.concat_tables(parts)
        return t.slice(row - self.starts(path)[first], rows)
