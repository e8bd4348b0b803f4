"""Parquet row groups decoded on demand, the most recently used few kept: bounded memory.

Used wherever episodes are read one at a time from shards far larger than memory (the release
builder copying episodes, the data service answering episode requests; the remote byte-range
reader uses the `Lru` alone), instead of each place keeping its own offsets and LRU. Each group's
bytes are checked against the CRC-32 its shard's footer records before decoding; shards are
opened through `ShardReader` (the footer's CRC-32 checked by whoever opens it with the
manifest's value: the block sources, the release builder).
"""

from __future__ import annotations

import bisect
from collections import OrderedDict
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Generic, TypeVar, cast

import pyarrow as pa

from dlo_data.errors import DatasetCorruptError
from dlo_data.store.shard_reader import ShardReader

T = TypeVar("T")
K = TypeVar("K", bound=Hashable)


class Lru(Generic[K, T]):
    """The last `keep` values made by `get(key, make)`; older ones are dropped (and handed to
    `drop`, e.g. to close an open file)."""

    def __init__(self, keep: int, drop: Callable[[T], None] | None = None) -> None:
        self.keep = keep
        self.drop = drop
        self._items: OrderedDict[K, T] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: object) -> bool:
        return key in self._items

    def get(self, key: K, make: Callable[[], T]) -> T:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        item = self._items[key] = make()
        while len(self._items) > self.keep:
            _, old = self._items.popitem(last=False)
            if self.drop is not None:
                self.drop(old)
        return item

    def clear(self) -> None:
        """Drop every value (each handed to `drop`)."""
        while self._items:
            _, old = self._items.popitem(last=False)
            if self.drop is not None:
                self.drop(old)


Shard = Path | ShardReader  # a file (opened here, any Parquet) or a reader the caller opened


class RowGroupCache(Generic[T]):
    """Row group g of a shard, as `convert(table, first_row)`; the last `keep` groups kept.

    A shard is named by a `ShardReader` the caller opened (with the manifest's footer CRC-32 and
    the schema checks: the block sources, the release builder) or by a path, opened here once
    as any Parquet file (`ShardReader(path, schema=False)`).
    """

    def __init__(self, convert: Callable[[pa.Table, int], T], keep: int = 4) -> None:
        self.convert = convert
        self._files: dict[Path, ShardReader] = {}
        self._groups: Lru[tuple[Path, int], T] = Lru(keep)

    def __len__(self) -> int:
        """How many decoded row groups are held now (at most `keep`)."""
        return len(self._groups)

    def _reader(self, shard: Shard) -> ShardReader:
        if isinstance(shard, ShardReader):
            return shard
        if shard not in self._files:
            self._files[shard] = ShardReader(shard, schema=False)
        return self._files[shard]

    def starts(self, shard: Shard) -> list[int]:
        """First row of each row group of the shard (opened once), then its row count."""
        return self._reader(shard).starts

    def group_of(self, shard: Shard, row: int) -> int:
        """Index of the row group holding `row`; a clear error when the file has no such row."""
        reader = self._reader(shard)
        starts = reader.starts
        g = bisect.bisect_right(starts, row) - 1
        if not 0 <= g < len(starts) - 1:
            raise DatasetCorruptError(f"row {row} is beyond the shard's {starts[-1]} rows",
                                      file=reader.name)
        return g

    def group(self, shard: Shard, g: int) -> T:
        """Row group `g`, decoded and converted once while it stays among the last `keep`."""
        reader = self._reader(shard)
        return self._groups.get(
            (reader.path, g),  # each group's bytes checked against its CRC-32 when decoded
            lambda: self.convert(reader.read_group(g), reader.starts[g]))

    def rows(self, shard: Shard, row: int, rows: int) -> pa.Table:
        """Rows [row, row + rows) as one Arrow table, across row groups (needs convert = table)."""
        first, last = self.group_of(shard, row), self.group_of(shard, row + rows - 1)
        parts = cast("list[pa.Table]", [self.group(shard, g) for g in range(first, last + 1)])
        t = parts[0] if len(parts) == 1 else pa.concat_tables(parts)
        return t.slice(row - self.starts(shard)[first], rows)

    def close(self) -> None:
        """Close the files this cache opened (readers handed in belong to the caller)."""
        for reader in self._files.values():
            reader.close()
        self._files.clear()
