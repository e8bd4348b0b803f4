"""The fast DataLoader path: the sampler yields whole batches, the dataset gathers each in one go.

`make_loader` builds a real `torch.utils.data.DataLoader` with `batch_size=None` and our
`BatchSampler` as its sampler, so each fetch is `dataset[positions]` (one gather per column)
instead of B `__getitem__` calls plus a Python-level stack. Workers (`num_workers > 0`) reopen
the memory-mapped columns and write batches straight into shared memory.
"""

from __future__ import annotations

from typing import Any

from torch.utils.data import DataLoader

from dlo_data.torch_data.datasets import Batch
from dlo_data.torch_data.sampler import BatchSampler


def passthrough(batch: Batch) -> Batch:
    """Collate for already-batched items: nothing to do."""
    return batch


def make_loader(
    dataset: Any,
    batch_size: int,
    *,
    shuffle: bool = True,
    seed: int = 0,
    drop_last: bool = False,
    num_workers: int = 0,
    pin_memory: bool = False,
    rank: int | None = None,
    world_size: int | None = None,
    sort_within_batch: bool = False,
    prefetch_factor: int | None = None,
    persistent_workers: bool = False,
    **loader_kwargs: Any,
) -> DataLoader:
    """A DataLoader over a dlo-data dataset; call `loader.sampler.set_epoch(e)` every epoch.

    `rank`/`world_size` default to torch.distributed's when it is initialised (else 0/1); each
    rank then sees a disjoint shard of every epoch's permutation.
    """
    sampler = BatchSampler(
        len(dataset), batch_size, shuffle=shuffle, seed=seed, drop_last=drop_last, rank=rank,
        world_size=world_size, sort_within_batch=sort_within_batch,
    )
    if num_workers > 0:
        loader_kwargs["prefetch_factor"] = prefetch_factor or 2
        loader_kwargs["persistent_workers"] = persistent_workers
    return DataLoader(
        dataset,
        sampler=sampler,
        batch_size=None,
        collate_fn=passthrough,
        num_workers=num_workers,
        pin_memory=pin_memory,
        **loader_kwargs,
    )
