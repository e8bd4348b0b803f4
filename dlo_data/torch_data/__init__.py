"""PyTorch loaders for dlo-data folders: datasets, a batch sampler, action features, GPU path.

Importing this package imports torch (`import dlo_data` alone does not). The fast path:

    ds = TransitionDataset("data/sim", features=("phi",), normalizer=True)
    loader = make_loader(ds, 4096, seed=0, num_workers=2, pin_memory=True)
    for epoch in range(epochs):
        loader.sampler.set_epoch(epoch)
        for batch in loader: ...

Item keys and shapes are documented in `datasets.py`; action encodings in `features.py`.
"""

from __future__ import annotations

from dlo_data.torch_data.collate import make_loader, passthrough
from dlo_data.torch_data.columns import ColumnStore, default_cache_dir
from dlo_data.torch_data.datasets import (
    FEATURES,
    EpisodeDataset,
    TorchColumns,
    TransitionDataset,
    WindowDataset,
)
from dlo_data.torch_data.features import command_vector, grasp_targets, phi, phi_from_state
from dlo_data.torch_data.gpu import DeviceDataset, DeviceLoader, fits_on_device
from dlo_data.torch_data.sampler import BatchSampler

__all__ = [
    "FEATURES",
    "BatchSampler",
    "ColumnStore",
    "DeviceDataset",
    "DeviceLoader",
    "EpisodeDataset",
    "TorchColumns",
    "TransitionDataset",
    "WindowDataset",
    "command_vector",
    "default_cache_dir",
    "fits_on_device",
    "grasp_targets",
    "make_loader",
    "passthrough",
    "phi",
    "phi_from_state",
]
