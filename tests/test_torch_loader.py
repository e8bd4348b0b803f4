"""Batch sampler and DataLoader path: determinism, rank shards, workers, GPU-resident path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from loader_fixtures import make_records, write_dataset

from dlo_data.torch_data import (
    BatchSampler,
    DeviceDataset,
    DeviceLoader,
    EpisodeDataset,
    TransitionDataset,
    WindowDataset,
    fits_on_device,
    make_loader,
)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("l") / "ds",
                         make_records(12, [9, 4, 11, 6] * 3, seed=7))


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


def _flat(sampler: BatchSampler) -> np.ndarray:
    return np.concatenate(list(sampler)) if len(sampler) else np.zeros(0, np.int64)


def test_shuffle_is_deterministic_by_seed_and_epoch() -> None:
    a, b = BatchSampler(1000, 64, seed=3), BatchSampler(1000, 64, seed=3)
    np.testing.assert_array_equal(_flat(a), _flat(b))
    first = _flat(a)
    a.set_epoch(1)
    second = _flat(a)
    assert not np.array_equal(first, second)
    assert sorted(first) == sorted(second) == list(range(1000))
    b.set_epoch(1)
    np.testing.assert_array_equal(_flat(b), second)
    assert not np.array_equal(_flat(BatchSampler(1000, 64, seed=4)), first)
    np.testing.assert_array_equal(_flat(BatchSampler(10, 3, shuffle=False)), np.arange(10))


@pytest.mark.parametrize("n,world", [(1000, 4), (1003, 4), (7, 3), (5, 8)])
def test_ranks_are_disjoint_and_cover(n: int, world: int) -> None:
    for drop_last in (False, True):
        shards = [_flat(BatchSampler(n, 16, seed=1, rank=r, world_size=world, drop_last=drop_last))
                  for r in range(world)]
        lens = {len(BatchSampler(n, 16, rank=r, world_size=world, drop_last=drop_last))
                for r in range(world)}
        assert len(lens) == 1  # every rank runs the same number of steps (DDP needs it)
        allidx = np.concatenate(shards)
        if drop_last:
            # disjoint; at most world-1 samples short of full coverage (and batch remainders)
            assert len(np.unique(allidx)) == len(allidx)
        else:
            assert set(allidx.tolist()) == set(range(n))  # full coverage
            pad = world * (-(-n // world)) - n
            assert len(allidx) - len(np.unique(allidx)) == pad  # only the padding repeats
            sizes = {len(s) for s in shards}
            assert len(sizes) == 1
        for r in range(world):
            for q in range(r + 1, world):
                overlap = set(shards[r].tolist()) & set(shards[q].tolist())
                assert drop_last is False or not overlap


def test_drop_last_and_sorting() -> None:
    s = BatchSampler(100, 32, drop_last=True, sort_within_batch=True)
    batches = list(s)
    assert len(batches) == len(s) == 3 and all(len(b) == 32 for b in batches)
    assert all((np.diff(b) > 0).all() for b in batches)
    assert len(BatchSampler(100, 32)) == 4


def test_loader_epoch_covers_every_transition_once(root: Path, cache: Path) -> None:
    ds = TransitionDataset(root, cache_dir=cache)
    loader = make_loader(ds, 8, seed=0)
    assert isinstance(loader, torch.utils.data.DataLoader)
    seen = [(int(e), int(s)) for b in loader for e, s in zip(b["episode_id"], b["step"])]
    assert len(seen) == len(set(seen)) == len(ds)


def _epoch(loader: torch.utils.data.DataLoader, epoch: int) -> dict[str, torch.Tensor]:
    loader.sampler.set_epoch(epoch)
    batches = list(loader)
    return {k: torch.cat([b[k] for b in batches]) for k in batches[0]}


def test_workers_give_the_same_batches(root: Path, cache: Path) -> None:
    ds = WindowDataset(root, 3, cache_dir=cache, features=("phi",))
    ref = _epoch(make_loader(ds, 16, seed=5), epoch=2)
    par = _epoch(make_loader(ds, 16, seed=5, num_workers=2, pin_memory=torch.cuda.is_available()),
                 epoch=2)
    assert set(ref) == set(par)
    for k in ref:
        torch.testing.assert_close(ref[k], par[k])
    # the per-epoch order differs, and is reproduced across loaders
    other = _epoch(make_loader(ds, 16, seed=5), epoch=3)
    assert not torch.equal(other["episode_id"] * 100 + other["step"],
                           ref["episode_id"] * 100 + ref["step"])


def test_episode_loader_pads(root: Path, cache: Path) -> None:
    ds = EpisodeDataset(root, cache_dir=cache)
    for b in make_loader(ds, 5, shuffle=False):
        assert b["states"].shape[1] == int(b["length"].max()) + 1
        assert (b["mask"].sum(1) == b["length"]).all()


def test_distributed_loaders_partition_the_epoch(root: Path, cache: Path) -> None:
    ds = TransitionDataset(root, cache_dir=cache)
    keys = []
    for r in range(3):
        e = _epoch(make_loader(ds, 4, seed=9, rank=r, world_size=3, drop_last=True), epoch=0)
        keys.append(set((e["episode_id"] * 100 + e["step"]).tolist()))
    assert not (keys[0] & keys[1]) and not (keys[1] & keys[2]) and not (keys[0] & keys[2])


def test_device_resident_path_matches_loader(root: Path, cache: Path) -> None:
    device = "cuda" if torch.cuda.is_available() else "cpu"
    ds = TransitionDataset(root, cache_dir=cache, features=("phi", "displacement"))
    assert fits_on_device(ds, device)
    dev = DeviceDataset(ds, device)
    dl = DeviceLoader(dev, 8, seed=11)
    dl.set_epoch(1)
    got = [b for b in dl]
    ref = _epoch(make_loader(ds, 8, seed=11), epoch=1)
    assert len(got) == len(dl)
    for k in ref:
        torch.testing.assert_close(torch.cat([b[k] for b in got]).cpu(), ref[k])
    assert got[0]["state"].device.type == torch.device(device).type
    w = WindowDataset(root, 5, pad=True, cache_dir=cache)
    wd = DeviceDataset(w, device)
    everything = np.arange(len(w))
    torch.testing.assert_close(wd[everything]["states"].cpu(), w[everything]["states"])


def test_buffer_reuse_never_touches_a_live_batch(root: Path, cache: Path) -> None:
    ds = TransitionDataset(root, cache_dir=cache)
    first = ds[np.arange(8)]
    keep = {k: v.clone() for k, v in first.items()}
    held_numpy = ds[np.arange(8, 16)]["state"].numpy()  # only a numpy view survives
    copy_np = held_numpy.copy()
    for _ in range(10):  # same shape, again and again
        ds[np.arange(16, 24)]
    for k in keep:
        assert torch.equal(first[k], keep[k]), k
    np.testing.assert_array_equal(held_numpy, copy_np)
    ptr = first["state"].untyped_storage().data_ptr()
    del first, held_numpy
    ptrs = {ds[np.arange(16, 24)]["state"].untyped_storage().data_ptr() for _ in range(3)}
    assert ptr in ptrs  # a released buffer is reused


def test_spawned_worker_reopens_the_memory_map(root: Path, cache: Path) -> None:
    """With spawn the dataset is pickled: arrays are dropped and the worker maps the cache."""
    ds = TransitionDataset(root, cache_dir=cache)
    ds.columns()  # opened in the parent; must not travel
    ref = _epoch(make_loader(ds, 32, seed=2), epoch=0)
    par = _epoch(make_loader(ds, 32, seed=2, num_workers=1, multiprocessing_context="spawn"),
                 epoch=0)
    for k in ref:
        torch.testing.assert_close(ref[k], par[k])


def test_plain_dataloader_with_default_collate_agrees(root: Path, cache: Path) -> None:
    """The slow, familiar path (per-item __getitem__ + default_collate) gives the same batches."""
    ds = WindowDataset(root, 2, cache_dir=cache, features=("target",))
    plain = list(torch.utils.data.DataLoader(ds, batch_size=7))
    fast = list(make_loader(ds, 7, shuffle=False))
    assert len(plain) == len(fast)
    for p, f in zip(plain, fast):
        for k in f:
            torch.testing.assert_close(p[k], f[k])


def test_import_dlo_data_stays_light() -> None:
    import subprocess
    import sys

    code = ("import sys, dlo_data, dlo_data.stats, dlo_data.store.reader; "
            "assert 'torch' not in sys.modules and 'datasets' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
