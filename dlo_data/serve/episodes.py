"""The server's reader: decodes only the Parquet row group an episode lives in, LRU-bounded.

`Dataset.blocks()` decodes whole shards and keeps them, which is right for a trainer but would
let a long-running server grow to the size of every dataset it ever served. Here one request
decodes one row group (whole episodes by construction) and at most `max_groups` stay decoded.
"""

from __future__ import annotations

from bisect import bisect_right
from collections import OrderedDict
from pathlib import Path

import pyarrow.parquet as pq

from dlo_data.errors import DatasetCorruptError
from dlo_data.store.reader import Block, Dataset


class RowGroupDataset(Dataset):
    """A local dataset whose `episode()` reads one row group at a time (not thread-safe)."""

    def __init__(self, root: str | Path, *, max_groups: int = 32, verify: str = "fast") -> None:
        super().__init__(root, verify=verify)
        idx = self.manifest.episodes
        self._where = {int(e): (int(s), int(r), int(n))
                       for e, s, r, n in zip(idx.id, idx.shard, idx.row, idx.rows)}
        self._files: dict[int, tuple[pq.ParquetFile, list[int]]] = {}
        self._lru: OrderedDict[tuple[int, int], Block] = OrderedDict()
        self.max_groups = max_groups

    def _file(self, shard: int) -> tuple[pq.ParquetFile, list[int]]:
        if shard not in self._files:
            pf = pq.ParquetFile(self.shard_path(shard))
            first = [0]
            for i in range(pf.metadata.num_row_groups):
                first.append(first[-1] + pf.metadata.row_group(i).num_rows)
            self._files[shard] = (pf, first)
        return self._files[shard]

    def _locate(self, episode_id: int) -> tuple[Block, int, int]:
        where = self._where.get(int(episode_id))
        if where is None:
            return super()._locate(episode_id)  # raises the reader's own "no episode" error
        shard, row, rows = where
        pf, first = self._file(shard)
        g = bisect_right(first, row) - 1
        block = self._lru.get((shard, g))
        if block is None:
            if not 0 <= g < pf.metadata.num_row_groups:
                raise DatasetCorruptError(f"episode {episode_id} starts past the last row",
                                          file=str(self.shard_path(shard)))
            block = Block.from_table(pf.read_row_group(g), first[g])
            self._lru[(shard, g)] = block
            while len(self._lru) > self.max_groups:
                self._lru.popitem(last=False)
        else:
            self._lru.move_to_end((shard, g))
        local = row - block.first_row
        if local + rows > len(block.step):
            raise DatasetCorruptError(f"episode {episode_id} crosses a row group boundary",
                                      file=str(self.shard_path(shard)))
        return block, local, rows
