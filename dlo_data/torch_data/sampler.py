"""Batch index sampler: whole batches as int64 arrays, deterministic, shardable across ranks.

The permutation of an epoch is a pure function of (seed, epoch), the same on every rank; rank r
takes every world_size-th entry of it, so ranks are disjoint and together cover the epoch. With
`drop_last=False` the permutation is padded by wrapping around so that every rank gets the same
number of samples (as DDP needs); those few padded samples are the only repeats.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from torch.utils.data import Sampler

from dlo_data.errors import DloDataError


def _dist_default() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class BatchSampler(Sampler[np.ndarray]):
    """Yields arrays of dataset positions, one per batch, for this rank and epoch."""

    def __init__(
        self,
        n: int,
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
        rank: int | None = None,
        world_size: int | None = None,
        sort_within_batch: bool = False,
    ) -> None:
        if batch_size < 1:
            raise DloDataError(f"batch_size must be >= 1, not {batch_size}")
        r, w = _dist_default() if rank is None and world_size is None else (rank or 0,
                                                                             world_size or 1)
        if not 0 <= r < w:
            raise DloDataError(f"rank {r} outside 0..{w - 1}")
        self.n, self.batch_size, self.shuffle, self.seed = int(n), int(batch_size), shuffle, seed
        self.drop_last, self.rank, self.world_size = drop_last, r, w
        self.sort_within_batch = sort_within_batch
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Call before each epoch so every epoch gets its own (reproducible) order."""
        self.epoch = int(epoch)

    @property
    def per_rank(self) -> int:
        if self.drop_last:
            return self.n // self.world_size
        return -(-self.n // self.world_size)

    def indices(self) -> np.ndarray:
        """This rank's positions for the current epoch, in order."""
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        else:
            order = np.arange(self.n)
        total = self.per_rank * self.world_size
        if total > self.n:  # pad by wrapping (only when drop_last is False)
            order = np.resize(order, total)
        return order[self.rank : total : self.world_size].astype(np.int64)

    def __iter__(self) -> Iterator[np.ndarray]:
        idx = self.indices()
        stop = len(idx) - len(idx) % self.batch_size if self.drop_last else len(idx)
        for start in range(0, stop, self.batch_size):
            b = idx[start : start + self.batch_size]
            yield np.sort(b) if self.sort_within_batch else b

    def __len__(self) -> int:
        m = self.per_rank
        return m // self.batch_size if self.drop_last else -(-m // self.batch_size)
