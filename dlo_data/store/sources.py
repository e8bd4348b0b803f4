"""Where an open dataset's decoded row groups come from: pluggable block sources.

The reader (`dlo_data.store.reader.Dataset`) knows the manifest's episode index and how to cut
episodes, transitions and windows out of decoded row groups (`Block`s); a `BlockSource` knows
where those blocks come from. Two local sources live here: `LocalShards` (the default: a
shard decoded whole on first read and kept within a byte budget, right for trainers) and
`RowGroupShards` (only the row group an episode lives in, the last few kept, right for a
long-running server). A remote source (`dlo_data.remote.dataset.RemoteShards`) fetches shards
or single row groups from a URL; it lives above the store and the facade
(`dlo_data.open_dataset(path_or_url, fetch=...)`) picks it, as mcap's `make_reader` picks a
reader, so the store itself never imports anything above it.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa

from dlo_data.errors import DatasetCorruptError, DloDataError
from dlo_data.schema import current_schema
from dlo_data.store.arrow_table import ACTION_COLUMNS, decode_rows
from dlo_data.store.manifest import ShardEntry
from dlo_data.store.row_groups import Lru, RowGroupCache
from dlo_data.store.shard_reader import ShardReader

N_SEG = current_schema().n_segments
# What every Block decodes (`decode_rows`); `iter_blocks(columns=)` adds only the ones named.
BLOCK_COLUMNS = ("episode_id", "step", "timestamp", "state", *ACTION_COLUMNS)


@dataclass
class Block:
    """One decoded row group: columns as numpy (states zero-copy) plus its Arrow table."""

    table: pa.Table
    first_row: int  # row offset of this block within its shard
    states: np.ndarray  # (rows, 70, 3) float32 view
    episode_id: np.ndarray
    step: np.ndarray
    active: np.ndarray  # (rows, 2) bool; False on last rows
    index: np.ndarray  # (rows, 2) int16
    delta: np.ndarray  # (rows, 2, 2) float32 view

    @classmethod
    def from_table(cls, table: pa.Table, first_row: int) -> Block:
        """The block of one decoded row group; columns not as the schema lays them out are
        `DatasetCorruptError`."""
        try:
            rows = decode_rows(table, N_SEG)
        except (KeyError, pa.ArrowInvalid) as exc:
            raise DatasetCorruptError(f"column layout differs from the schema ({exc})") from exc
        return cls(table=table, first_row=first_row, states=rows.states,
                   episode_id=rows.episode_id, step=rows.step, active=rows.active,
                   index=rows.index, delta=rows.delta)


class BlockSource(Protocol):
    """What a reader needs from wherever a dataset's shards are."""

    def shard_path(self, shard: ShardEntry) -> Path:
        """A local file with the shard's Parquet bytes (fetched and verified first if remote)."""
        ...

    def shard_blocks(self, shard: ShardEntry) -> list[Block]:
        """Every row group of the shard, decoded (whole-dataset reads such as `arrays()`)."""
        ...

    def iter_blocks(self, shard: ShardEntry,
                    columns: Sequence[str] | None = None) -> Iterator[Block]:
        """Every row group of the shard decoded in turn and not kept (streaming whole datasets
        once, as the torch column cache does, without a decoded shard in memory). `columns`:
        decode only `BLOCK_COLUMNS` and these (the ones the shard has) instead of every one."""
        ...

    def episode_block(self, shard: ShardEntry, episode_id: int, row: int, rows: int) -> Block:
        """The decoded row group holding rows [row, row + rows) of the shard: one episode,
        whole in one group by construction; a group that does not hold them is an error."""
        ...


READER_CACHE_ENV = "DLO_DATA_READER_CACHE_MB"
DEFAULT_READER_CACHE_MB = 512


def env_size_bytes(name: str, default: float, unit: str) -> int:
    """A size budget from environment variable `name`, in `unit` ("megabytes" or "gigabytes"),
    as bytes; `default` when unset; a value that is not a number is one clear error."""
    raw = os.environ.get(name, "")
    try:
        value = float(raw) if raw.strip() else float(default)
    except ValueError:
        raise DloDataError(f"{name} must be a number of {unit}, not {raw!r}") from None
    return max(int(value * (1 << (20 if unit == "megabytes" else 30))), 0)


def reader_cache_bytes() -> int:
    """The decoded-shard budget of one open dataset: `$DLO_DATA_READER_CACHE_MB` (default 512)."""
    return env_size_bytes(READER_CACHE_ENV, DEFAULT_READER_CACHE_MB, "megabytes")


class ShardCache:
    """Decoded shards by id, least recently used dropped beyond a byte budget.

    Without a bound, reading a whole dataset episode by episode (release, export, stats) kept
    every decoded shard, so memory grew with the dataset. The shard in use is always kept,
    even when it alone exceeds the budget; arrays already handed out stay valid after eviction
    (they hold their own reference to the Arrow buffers).
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[int, tuple[list[Block], int]] = OrderedDict()
        self.bytes = 0

    def __contains__(self, shard_id: object) -> bool:
        return shard_id in self._items

    def __len__(self) -> int:
        return len(self._items)

    def get(self, shard_id: int) -> list[Block] | None:
        item = self._items.get(shard_id)
        if item is None:
            return None
        self._items.move_to_end(shard_id)
        return item[0]

    def put(self, shard_id: int, blocks: list[Block]) -> None:
        size = sum(b.table.nbytes for b in blocks)
        old = self._items.pop(shard_id, None)
        if old is not None:
            self.bytes -= old[1]
        self._items[shard_id] = (blocks, size)
        self.bytes += size
        while self.bytes > self.max_bytes and len(self._items) > 1:
            _, (_, freed) = self._items.popitem(last=False)
            self.bytes -= freed


OPEN_SHARDS = 32  # shards one source keeps open (footers parsed and checked; a file each)


def _blocks_of(reader: ShardReader, columns: Sequence[str] | None = None) -> Iterator[Block]:
    """Each row group of an opened shard as a Block, its CRC-32 checked before decoding (the
    whole group's bytes: a pushdown skips decoding columns, not checking them). `columns`:
    `BLOCK_COLUMNS` and these, where the shard has them (one written before a column lacks
    it: the block's table does too, as it would reading every column)."""
    wanted: list[str] | None = None
    if columns is not None:
        have = set(reader.file.schema_arrow.names)
        wanted = [c for c in dict.fromkeys((*BLOCK_COLUMNS, *columns)) if c in have]
    for g in range(reader.num_row_groups):
        table = reader.read_group(g, wanted)
        try:
            yield Block.from_table(table, reader.starts[g])
        except DatasetCorruptError as exc:
            raise DatasetCorruptError(exc.reason, file=reader.name) from exc


class LocalShards:
    """The default source: shard files under a dataset folder, each decoded whole on first read
    and kept in a `ShardCache` (`$DLO_DATA_READER_CACHE_MB`).

    Each shard is opened once (`open_shard`: the footer's CRC-32 and schema version checked)
    and kept open, the last `OPEN_SHARDS` of them: `open_dataset`'s footer check opens them
    through here, so the first read of an episode parses and checks no footer again.
    """

    def __init__(self, root: str | Path, *, cache_bytes: int | None = None) -> None:
        self.root = Path(root)
        self.shards = ShardCache(reader_cache_bytes() if cache_bytes is None else cache_bytes)
        self.open_shards: Lru[int, ShardReader] = Lru(OPEN_SHARDS, drop=ShardReader.close)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r})"

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)  # open files do not travel: a copy opens (checks) again
        state["open_shards"] = Lru(OPEN_SHARDS, drop=ShardReader.close)
        return state

    def shard_path(self, shard: ShardEntry) -> Path:
        return self.root / shard.parquet.path

    def open_shard(self, shard: ShardEntry) -> ShardReader:
        """The shard opened and checked (footer CRC-32 from the manifest, schema version), once
        while it stays among the last `OPEN_SHARDS` opened."""
        return self.open_shards.get(shard.id, lambda: ShardReader(
            self.shard_path(shard), footer_crc32=shard.footer_crc32))

    def iter_blocks(self, shard: ShardEntry,
                    columns: Sequence[str] | None = None) -> Iterator[Block]:
        return _blocks_of(self.open_shard(shard), columns)

    def shard_blocks(self, shard: ShardEntry) -> list[Block]:
        cached = self.shards.get(shard.id)
        if cached is None:
            cached = list(self.iter_blocks(shard))
            self.shards.put(shard.id, cached)
        return cached

    def episode_block(self, shard: ShardEntry, episode_id: int, row: int, rows: int) -> Block:
        for b in self.shard_blocks(shard):
            if b.first_row <= row < b.first_row + len(b.step):
                if row - b.first_row + rows > len(b.step):
                    break
                return b
        raise DatasetCorruptError(
            f"episode {episode_id} not found at rows {row}..{row + rows} of its shard",
            file=str(self.shard_path(shard)))


class RowGroupShards(LocalShards):
    """Local shard files read one row group at a time: an episode read decodes only the group it
    lives in and at most `keep` groups stay decoded (`open_dataset(path, fetch="row_group")`).

    Whole-shard decoding is right for a trainer but would let a long-running server grow to the
    size of every dataset it ever served; the service opens its datasets this way. Whole-shard
    reads (`arrays()`) still go through the `LocalShards` cache. Not thread-safe.
    """

    def __init__(self, root: str | Path, *, keep: int = 32) -> None:
        super().__init__(root)
        self.groups: RowGroupCache[Block] = RowGroupCache(Block.from_table, keep=keep)

    def episode_block(self, shard: ShardEntry, episode_id: int, row: int, rows: int) -> Block:
        reader = self.open_shard(shard)
        block = self.groups.group(reader, self.groups.group_of(reader, row))
        if row - block.first_row + rows > len(block.step):
            raise DatasetCorruptError(f"episode {episode_id} crosses a row group boundary",
                                      file=reader.name)
        return block
