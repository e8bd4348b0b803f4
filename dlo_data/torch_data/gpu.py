"""Keep a whole dataset resident on the accelerator and gather batches there.

The paper's 2.42 M transitions are ~2.1 GB of float32 states: that fits on any training GPU, and
then a batch is one on-device `index_select` per column, with no host work, no workers and no
host-to-device copy beyond the index vector. The batch order comes from the same `BatchSampler`
as the CPU path, so a seed gives the same batches on either path.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import torch

from dlo_data.errors import DloDataError
from dlo_data.torch_data.datasets import Batch, TorchColumns, _ColumnDataset
from dlo_data.torch_data.sampler import BatchSampler


def resident_bytes(dataset: _ColumnDataset) -> int:
    """Device memory the columns and index tables of `dataset` need."""
    tables = sum(t.numel() * t.element_size() for t in dataset.tables().values())
    return dataset.columns().nbytes + tables


def fits_on_device(dataset: _ColumnDataset, device: torch.device | str,
                   headroom: float = 0.5) -> bool:
    """True when the dataset takes at most `headroom` of the device's free memory."""
    dev = torch.device(device)
    if dev.type != "cuda":
        return True
    free, _ = torch.cuda.mem_get_info(dev)
    return resident_bytes(dataset) <= headroom * free


class DeviceDataset:
    """A dlo-data dataset copied to `device`; `ds[positions]` gathers on the device."""

    def __init__(self, dataset: _ColumnDataset, device: torch.device | str = "cuda", *,
                 headroom: float = 0.5) -> None:
        self.device = torch.device(device)
        if not fits_on_device(dataset, self.device, headroom):
            raise DloDataError(
                f"dataset needs {resident_bytes(dataset) / 1e9:.2f} GB, more than {headroom:.0%} "
                f"of the free memory of {self.device}; use make_loader instead",
                file=str(dataset.store.roots[0]))
        self.base = dataset
        self.columns: TorchColumns = dataset.columns().to(self.device)
        self.tables = {k: v.to(self.device) for k, v in dataset.tables().items()}

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, positions: Any) -> Batch:
        pos = torch.as_tensor(positions, dtype=torch.long).to(self.device, non_blocking=True)
        return self.base.gather(pos, self.columns, self.tables)


class DeviceLoader:
    """Iterates device-resident batches in `BatchSampler` order (seeded, rank-aware)."""

    def __init__(self, dataset: DeviceDataset, batch_size: int, **sampler_kwargs: Any) -> None:
        self.dataset = dataset
        self.sampler = BatchSampler(len(dataset), batch_size, **sampler_kwargs)

    def set_epoch(self, epoch: int) -> None:
        self.sampler.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.sampler)

    def __iter__(self) -> Iterator[Batch]:
        order = torch.from_numpy(self.sampler.indices())
        if self.dataset.device.type == "cuda":
            order = order.pin_memory()
        order = order.to(self.dataset.device, non_blocking=True)
        s, n = self.sampler, len(order)
        stop = n - n % s.batch_size if s.drop_last else n
        for start in range(0, stop, s.batch_size):
            b = order[start : start + s.batch_size]
            if s.sort_within_batch:
                b = b.sort().values
            yield self.dataset.base.gather(b, self.dataset.columns, self.dataset.tables)
