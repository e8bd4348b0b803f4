"""Transition, window and episode datasets agree with the store reader, item by item."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from loader_fixtures import make_records, write_dataset

from dlo_data.errors import DatasetCorruptError, DloDataError
from dlo_data.store.reader import open_dataset
from dlo_data.torch_data import EpisodeDataset, TransitionDataset, WindowDataset

LENGTHS = [5, 12, 3, 1, 9, 7, 10, 2, 8, 6]


@pytest.fixture(scope="module")
def ds_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ds") / "sim"
    recs = make_records(len(LENGTHS), LENGTHS, seed=1)
    # small shards and row groups: episodes spread over several of each
    return write_dataset(root, recs, target_shard_bytes=20 * 900, row_group_bytes=8 * 900)


@pytest.fixture(scope="module")
def real_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ds") / "real"
    recs = make_records(3, 4, seed=2, first_id=100, source="real", rope_id="blue",
                        recipe_id="rec-a")
    recs += make_records(2, 6, seed=3, first_id=200, source="real", rope_id="white",
                         recipe_id="rec-b")
    return write_dataset(root, recs)


@pytest.fixture()
def cache(tmp_path: Path) -> Path:
    return tmp_path / "cache"


def test_transitions_match_reader(ds_root: Path, cache: Path) -> None:
    ds = TransitionDataset(ds_root, cache_dir=cache)
    ref = open_dataset(ds_root)
    assert len(open_dataset(ds_root).manifest.shards) > 1
    assert len(ds) == ref.n_transitions == sum(LENGTHS)
    b = ds[np.arange(len(ds))]
    i = 0
    for tr in ref.transitions():
        n = len(tr.active)
        sl = slice(i, i + n)
        np.testing.assert_array_equal(b["state"][sl].numpy(), tr.state)
        np.testing.assert_array_equal(b["next_state"][sl].numpy(), tr.next_state)
        np.testing.assert_array_equal(b["active"][sl].numpy(), tr.active)
        np.testing.assert_array_equal(b["index"][sl].numpy(), tr.index)
        np.testing.assert_array_equal(b["delta"][sl].numpy(), tr.delta)
        assert (b["episode_id"][sl] == tr.episode_id).all()
        np.testing.assert_array_equal(b["step"][sl].numpy(), np.arange(n))
        i += n
    assert i == len(ds)


def test_transition_shapes_and_dtypes(ds_root: Path, cache: Path) -> None:
    ds = TransitionDataset(ds_root, cache_dir=cache, features=("target", "phi", "displacement"))
    expect = {
        "state": ((70, 3), torch.float32), "next_state": ((70, 3), torch.float32),
        "action": ((2, 4), torch.float32), "active": ((2,), torch.bool),
        "index": ((2,), torch.int64), "delta": ((2, 2), torch.float32),
        "target": ((2, 3), torch.float32), "phi": ((70, 12), torch.float32),
        "displacement": ((70, 3), torch.float32), "episode_id": ((), torch.int64),
        "step": ((), torch.int64), "dataset": ((), torch.int64),
    }
    item = ds[3]
    batch = ds[[0, 5, 7]]
    assert set(item) == set(expect) == set(batch)
    for k, (shape, dtype) in expect.items():
        assert tuple(item[k].shape) == shape, k
        assert tuple(batch[k].shape) == (3, *shape), k
        assert item[k].dtype == dtype == batch[k].dtype, k
    for k in expect:  # an item is the batch of one
        torch.testing.assert_close(ds[5][k], batch[k][1])
    torch.testing.assert_close(batch["displacement"], batch["next_state"] - batch["state"])
    assert ds[-1]["step"] == ds[len(ds) - 1]["step"]
    with pytest.raises(IndexError):
        ds[len(ds)]
    with pytest.raises(IndexError):
        ds[[0, len(ds)]]


@pytest.mark.parametrize("k", [1, 3, 8])
def test_windows_never_cross_episodes(ds_root: Path, cache: Path, k: int) -> None:
    ds = WindowDataset(ds_root, k, cache_dir=cache)
    ref = open_dataset(ds_root)
    expected = sum(max(t - k + 1, 0) for t in LENGTHS)
    assert len(ds) == expected
    b = ds[np.arange(len(ds))]
    assert b["states"].shape == (expected, k + 1, 70, 3)
    assert b["action"].shape == (expected, k, 2, 4) and b["mask"].all()
    i = 0
    for w in ref.windows(k):
        n = len(w.states)
        sl = slice(i, i + n)
        assert (b["episode_id"][sl] == w.episode_id).all()
        np.testing.assert_array_equal(b["step"][sl].numpy(), np.arange(n))
        np.testing.assert_array_equal(b["states"][sl].numpy(), w.states)
        np.testing.assert_array_equal(b["delta"][sl].numpy(), w.delta)
        np.testing.assert_array_equal(b["index"][sl].numpy(), w.index)
        i += n
    assert i == expected
    # every window's last state is a state of the same episode, at step start + k
    eps = {e.episode_id: e for e in ref.episodes()}
    for j in range(len(ds)):
        e = eps[int(b["episode_id"][j])]
        s = int(b["step"][j])
        assert s + k <= e.n_transitions
        np.testing.assert_array_equal(b["states"][j, -1].numpy(), e.states[s + k])


def test_window_stride(ds_root: Path, cache: Path) -> None:
    ds = WindowDataset(ds_root, 2, stride=3, cache_dir=cache)
    assert len(ds) == sum((t - 2) // 3 + 1 for t in LENGTHS if t >= 2)
    assert (ds[np.arange(len(ds))]["step"] % 3 == 0).all()


def test_window_padding_and_mask(ds_root: Path, cache: Path) -> None:
    k = 6
    ds = WindowDataset(ds_root, k, pad=True, cache_dir=cache)
    ref = open_dataset(ds_root)
    assert len(ds) == sum(t - k + 1 if t >= k else 1 for t in LENGTHS)
    b = ds[np.arange(len(ds))]
    lengths = b["mask"].sum(1)
    for j in np.flatnonzero((lengths < k).numpy()):
        e = ref.episode(int(b["episode_id"][j]))
        t = e.n_transitions
        assert int(lengths[j]) == t < k and int(b["step"][j]) == 0
        np.testing.assert_array_equal(b["states"][j, : t + 1].numpy(), e.states)
        # padding repeats the last state and carries no action
        assert (b["states"][j, t + 1 :] == b["states"][j, t]).all()
        assert (b["action"][j, t:] == 0).all() and not b["active"][j, t:].any()
        np.testing.assert_array_equal(b["delta"][j, :t].numpy(), e.delta)
    # a batch without short episodes goes through the strided path and gives the same values
    full = np.flatnonzero((lengths == k).numpy())
    fast = ds[full]
    for key in ("states", "action", "mask", "episode_id", "step"):
        torch.testing.assert_close(fast[key], b[key][full])


def test_episode_dataset(ds_root: Path, cache: Path) -> None:
    ds = EpisodeDataset(ds_root, cache_dir=cache, features=("phi",))
    ref = open_dataset(ds_root)
    assert len(ds) == len(LENGTHS)
    for i, e in enumerate(ref.episodes()):
        item = ds[i]
        assert item["states"].shape == (e.n_transitions + 1, 70, 3)
        assert item["phi"].shape == (e.n_transitions, 70, 12)
        np.testing.assert_array_equal(item["states"].numpy(), e.states)
        assert int(item["length"]) == e.n_transitions and item["mask"].all()
    b = ds[[0, 1, 2]]
    assert b["states"].shape == (3, max(LENGTHS[:3]) + 1, 70, 3)
    assert b["mask"].sum(1).tolist() == LENGTHS[:3]


def test_filters_and_multiple_folders(ds_root: Path, real_root: Path, cache: Path) -> None:
    both = TransitionDataset([ds_root, real_root], cache_dir=cache)
    assert len(both) == sum(LENGTHS) + 3 * 4 + 2 * 6
    real = TransitionDataset([ds_root, real_root], source="real", cache_dir=cache)
    assert len(real) == 24 and (real[np.arange(24)]["dataset"] == 1).all()
    blue = TransitionDataset([ds_root, real_root], rope="blue", cache_dir=cache)
    assert len(blue) == 12
    assert len(TransitionDataset(real_root, recipe=["rec-b"], cache_dir=cache)) == 12
    picked = TransitionDataset([ds_root, real_root], episodes=[1, 100], cache_dir=cache)
    assert len(picked) == LENGTHS[1] + 4
    assert set(picked[np.arange(len(picked))]["episode_id"].tolist()) == {1, 100}
    # an id list applies to every folder; a mapping picks per folder
    per = TransitionDataset([ds_root, ds_root], episodes={1: [0]}, cache_dir=cache)
    assert len(per) == LENGTHS[0]
    assert (per[np.arange(len(per))]["dataset"] == 1).all()
    assert len(TransitionDataset([ds_root, ds_root], episodes=[0], cache_dir=cache)) == 10


def test_splits_from_mapping_and_manifest(tmp_path: Path, cache: Path) -> None:
    root = write_dataset(tmp_path / "rel", make_records(6, 3, seed=4))
    splits = {"train": [0, 1, 2, 3], "test": [4, 5]}
    train = TransitionDataset(root, split="train", splits=splits, cache_dir=cache)
    test = TransitionDataset(root, split="test", splits=splits, cache_dir=cache)
    assert len(train) == 12 and len(test) == 6
    with pytest.raises(DloDataError, match="manifest.json"):
        TransitionDataset(root, split="train", cache_dir=cache)
    # a release manifest's splits block
    m = json.loads((root / "manifest.json").read_text())
    m["splits"] = {"train": {"episodes": [0, 1, 2, 3, 4]}, "test": [5]}
    (root / "manifest.json").write_text(json.dumps(m))
    assert len(TransitionDataset(root, split="train", cache_dir=cache)) == 15
    assert len(TransitionDataset(root, split="test", cache_dir=cache)) == 3
    with pytest.raises(DloDataError, match="split 'val'"):
        TransitionDataset(root, split="val", cache_dir=cache)


def test_splits_from_a_release_manifest(tmp_path: Path, cache: Path) -> None:
    """Releases record splits per config: source.release.splits[config][split].episode_ids."""
    root = write_dataset(tmp_path / "rel", make_records(6, 3, seed=4))
    m = json.loads((root / "manifest.json").read_text())
    m["source"]["release"] = {"splits": {
        "sim": {"train": {"episodes": 3, "episode_ids": [0, 1, 2]},
                "test": {"episodes": 1, "episode_ids": [5]}},
        "real": {"train": {"episodes": 1, "episode_ids": [3]}}}}
    (root / "manifest.json").write_text(json.dumps(m))
    assert len(TransitionDataset(root, split="train", cache_dir=cache)) == 12
    test = TransitionDataset(root, split="test", cache_dir=cache)
    assert set(test[np.arange(len(test))]["episode_id"].tolist()) == {5}


def test_pickle_drops_arrays_and_reopens(ds_root: Path, cache: Path) -> None:
    ds = TransitionDataset(ds_root, cache_dir=cache)
    before = ds[np.arange(10)]
    blob = pickle.dumps(ds)
    assert len(blob) < 200_000  # index tables only, no decoded states
    clone = pickle.loads(blob)
    assert clone._cols is None
    after = clone[np.arange(10)]
    for k in before:
        torch.testing.assert_close(before[k], after[k])
    assert isinstance(clone.columns().states, torch.Tensor)


def test_cache_is_reused_and_memory_mode_agrees(ds_root: Path, cache: Path) -> None:
    a = TransitionDataset(ds_root, cache_dir=cache)
    a.columns()
    files = list(cache.glob("*/states.npy"))
    assert len(files) == 1
    mtime = files[0].stat().st_mtime_ns
    b = TransitionDataset(ds_root, cache_dir=cache)
    b.columns()
    assert files[0].stat().st_mtime_ns == mtime
    assert isinstance(b.store.arrays()["states"], np.memmap)
    mem = TransitionDataset(ds_root, storage="memory")
    x, y = a[np.arange(len(a))], mem[np.arange(len(mem))]
    for k in x:
        torch.testing.assert_close(x[k], y[k])


def test_corrupt_cache_names_the_file(ds_root: Path, cache: Path) -> None:
    ds = TransitionDataset(ds_root, cache_dir=cache)
    ds.columns()
    (p,) = cache.glob("*/meta.npy")
    p.write_bytes(b"garbage")
    with pytest.raises(DatasetCorruptError, match="meta.npy"):
        TransitionDataset(ds_root, cache_dir=cache).columns()


def test_bad_arguments(ds_root: Path, cache: Path) -> None:
    with pytest.raises(DloDataError, match="unknown features"):
        TransitionDataset(ds_root, features=("velocity",), cache_dir=cache)
    with pytest.raises(DloDataError, match="k and stride"):
        WindowDataset(ds_root, 0, cache_dir=cache)
    with pytest.raises(DloDataError):
        TransitionDataset(ds_root / "nope", cache_dir=cache)


def test_splits_of_a_built_release(tmp_path: Path, cache: Path) -> None:
    """End to end with the release builder: its split names select disjoint episodes."""
    build = pytest.importorskip("dlo_data.release.build")
    src = write_dataset(tmp_path / "src", make_records(30, 3, seed=6))
    out = tmp_path / "release"
    build.build_release([src], out, build.ReleaseOptions(mcap=False, figures=False))
    parts = {s: TransitionDataset(out, split=s, cache_dir=cache, normalizer=True)
             for s in ("train", "validation", "test")}
    assert sum(len(p) for p in parts.values()) == 90
    ids = {s: set(p[np.arange(len(p))]["episode_id"].tolist()) for s, p in parts.items()}
    assert not (ids["train"] & ids["test"]) and not (ids["train"] & ids["validation"])
    assert all(ids.values())
