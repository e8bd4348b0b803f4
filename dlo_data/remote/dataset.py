"""A `Dataset` over a remote URL that fetches data the first time it is read.

Opening costs one manifest download. With `fetch="shard"` (default) `episode(i)` downloads and
sha256-verifies the whole shard holding episode i, once; with `fetch="row_group"` it reads only
that episode's Parquet row group by byte range (checked structurally, see `rowgroups.py`), for
browsing big datasets (the last `max_groups` decoded groups are kept, their bytes are not); a
shard already in the cache is always read from there. `arrays()` and anything else that wants
whole shards fetches them whole. The rest is the local reader.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.errors import DatasetCorruptError
from dlo_data.remote.fetch import RetryPolicy
from dlo_data.remote.mirror import Mirror
from dlo_data.remote.rowgroups import RowGroupReader
from dlo_data.store.reader import Block, Dataset
from dlo_data.store.row_groups import Lru


class RemoteDataset(Dataset):
    """`open_dataset` semantics for a URL, with data fetched lazily into the cache."""

    def __init__(
        self,
        url: str,
        cache_dir: str | Path | None = None,
        *,
        token: str | None = None,
        storage_options: dict[str, Any] | None = None,
        policy: RetryPolicy = RetryPolicy(),
        fetch: str = "shard",
        max_groups: int = 32,
    ) -> None:
        if fetch not in ("shard", "row_group"):
            raise ValueError("fetch must be 'shard' or 'row_group'")
        self.fetch = fetch
        self.mirror = Mirror(url, cache_dir, token=token, storage_options=storage_options,
                             policy=policy)
        self.mirror.sync_manifest()
        # Shards are verified by sha256 as they arrive, which is stronger than verify="full".
        super().__init__(self.mirror.root, verify="none")
        self.url = self.mirror.url
        idx = self.manifest.episodes
        self._where = {int(e): (int(s), int(r), int(n))
                       for e, s, r, n in zip(idx.id, idx.shard, idx.row, idx.rows)}
        self._readers: dict[int, RowGroupReader] = {}
        self._groups: Lru[tuple[int, int], Block] = Lru(max_groups)

    def shard_path(self, shard_id: int) -> Path:
        return self.mirror.fetch(self._shards[shard_id].parquet)

    def prefetch(self, workers: int = 4) -> None:
        """Download every shard now (e.g. before a training run goes offline)."""
        self.mirror.fetch_all(workers=workers)

    def _locate(self, episode_id: int) -> tuple[Block, int, int]:
        where = self._where.get(int(episode_id))
        if where is None or self.fetch == "shard":
            return super()._locate(episode_id)
        shard, row, rows = where
        entry = self._shards[shard]
        if shard in self._blocks or self.mirror.is_cached(entry.parquet):
            return super()._locate(episode_id)
        path, url = self.mirror.remote(entry.parquet.path)
        reader = self._readers.get(shard)
        if reader is None:
            reader = self._readers[shard] = RowGroupReader(
                self.mirror.fs, path, entry.parquet.bytes, entry.rows, url=url,
                policy=self.mirror.policy, footer_crc32=entry.footer_crc32)
        g = reader.group_of(row)
        block = self._groups.get(
            (shard, g), lambda: Block.from_table(reader.read(g), reader.first_rows[g]))
        local = row - block.first_row
        ids, steps = block.episode_id[local: local + rows], block.step[local: local + rows]
        if len(ids) != rows or not (np.all(ids == episode_id)
                                    and np.array_equal(steps, np.arange(rows))):
            raise DatasetCorruptError(f"row group {g} does not hold episode {episode_id} at the "
                                      "rows the manifest names", file=url)
        return block, local, rows

    def __repr__(self) -> str:
        return (f"RemoteDataset({self.url!r}, episodes={self.n_episodes}, "
                f"transitions={self.n_transitions}, cache={str(self.root)!r})")
