"""The server's reader: decodes only the Parquet row group an episode lives in, LRU-bounded.

`Dataset.blocks()` decodes whole shards and keeps them, which is right for a trainer but would
let a long-running server grow to the size of every dataset it ever served. Here one request
decodes one row group (whole episodes by construction) and at most `max_groups` stay decoded.
"""

from __future__ import annotations

from pathlib import Path

from dlo_data.errors import DatasetCorruptError
from dlo_data.store.reader import Block, Dataset
from dlo_data.store.row_groups import RowGroupCache


class RowGroupDataset(Dataset):
    """A local dataset whose `episode()` reads one row group at a time (not thread-safe)."""

    def __init__(self, root: str | Path, *, max_groups: int = 32, verify: str = "fast") -> None:
        super().__init__(root, verify=verify)
        idx = self.manifest.episodes
        self._where = {int(e): (int(s), int(r), int(n))
                       for e, s, r, n in zip(idx.id, idx.shard, idx.row, idx.rows)}
        self._groups: RowGroupCache[Block] = RowGroupCache(Block.from_table, keep=max_groups)

    def _locate(self, episode_id: int) -> tuple[Block, int, int]:
        where = self._where.get(int(episode_id))
        if where is None:
            return super()._locate(episode_id)  # raises the reader's own "no episode" error
        shard, row, rows = where
        path = self.shard_path(shard)
        block = self._groups.group(path, self._groups.group_of(path, row))
        local = row - block.first_row
        if local + rows > len(block.step):
            raise DatasetCorruptError(f"episode {episode_id} crosses a row group boundary",
                                      file=str(self.shard_path(shard)))
        return block, local, rows
