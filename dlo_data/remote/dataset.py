"""A block source over a remote URL that fetches data the first time it is read.

The store's reader (`dlo_data.store.reader.Dataset`) is given this source by
`open_remote_dataset` (and so by `dlo_data.open_dataset(url, fetch=...)`); the manifest is
synced into the cache first, so opening costs one manifest download. With `fetch="shard"`
(default) an episode read downloads and sha256-verifies the whole shard holding it, once; with
`fetch="row_group"` it reads only that episode's Parquet row group by byte range (checked
structurally, see `rowgroups.py`), for browsing big datasets (the last `max_groups` decoded
groups are kept, their bytes are not); a shard already in the cache is always read from there.
`arrays()` and anything else that wants whole shards fetches them whole.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np

from dlo_data.errors import DatasetCorruptError
from dlo_data.remote.mirror import Mirror
from dlo_data.remote.rowgroups import RowGroupReader
from dlo_data.store.row_groups import Lru
from dlo_data.store.sources import Block, LocalShards

if TYPE_CHECKING:  # pragma: no cover
    from pathlib import Path

    from dlo_data.store.manifest import ShardEntry

LazyFetch = Literal["shard", "row_group"]


class RemoteShards(LocalShards):
    """Shards of a URL: fetched (sha256-verified) into the mirror's cache folder on first read,
    then decoded like local ones; with `fetch="row_group"` an episode of a shard not yet cached
    is read as one row group by byte range instead."""

    def __init__(self, mirror: Mirror, *, fetch: LazyFetch = "shard",
                 max_groups: int = 32) -> None:
        if fetch not in ("shard", "row_group"):
            raise ValueError("fetch must be 'shard' or 'row_group'")
        super().__init__(mirror.root)
        self.mirror = mirror
        self.url = mirror.url
        self.fetch = fetch
        self.readers: dict[int, RowGroupReader] = {}  # shard id -> its byte-range reader
        self.groups: Lru[tuple[int, int], Block] = Lru(max_groups)

    def __repr__(self) -> str:
        return f"RemoteShards({self.url!r}, fetch={self.fetch!r}, cache={str(self.root)!r})"

    def shard_path(self, shard: ShardEntry) -> Path:
        return self.mirror.fetch(shard.parquet)

    def prefetch(self, workers: int = 4) -> None:
        """Download every shard now (e.g. before a training run goes offline)."""
        self.mirror.fetch_all(workers=workers)

    def episode_block(self, shard: ShardEntry, episode_id: int, row: int, rows: int) -> Block:
        if (self.fetch == "shard" or shard.id in self.shards
                or self.mirror.is_cached(shard.parquet)):
            return super().episode_block(shard, episode_id, row, rows)
        path, url = self.mirror.remote(shard.parquet.path)
        reader = self.readers.get(shard.id)
        if reader is None:
            reader = self.readers[shard.id] = RowGroupReader(
                self.mirror.fs, path, shard.parquet.bytes, shard.rows, url=url,
                policy=self.mirror.policy, footer_crc32=shard.footer_crc32)
        g = reader.group_of(row)
        block = self.groups.get(
            (shard.id, g), lambda: Block.from_table(reader.read(g), reader.first_rows[g]))
        local = row - block.first_row
        ids, steps = block.episode_id[local: local + rows], block.step[local: local + rows]
        if len(ids) != rows or not (np.all(ids == episode_id)
                                    and np.array_equal(steps, np.arange(rows))):
            raise DatasetCorruptError(f"row group {g} does not hold episode {episode_id} at the "
                                      "rows the manifest names", file=url)
        return block
