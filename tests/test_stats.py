"""Statistics: exact moments in any merge order, quantiles, the zero-variance guard, Normalizer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from loader_fixtures import make_records, write_dataset
from typer.testing import CliRunner

from dlo_data.cli import app
from dlo_data.stats import (
    STD_FLOOR,
    Moments,
    Normalizer,
    StatsAccumulator,
    compute_stats,
    dataset_stats,
)
from dlo_data.store.manifest import load_manifest


def test_moments_match_numpy_in_any_merge_order() -> None:
    g = np.random.default_rng(0)
    x = g.normal([0.3, -0.2, 0.005], [0.1, 0.2, 0.0], (5000, 3))
    parts = np.array_split(x, 7)
    a = Moments.empty(3, -2, 2)
    for p in parts:
        a.add(p)
    b = Moments.empty(3, -2, 2)
    for p in reversed(parts):
        m = Moments.empty(3, -2, 2)
        m.add(p)
        b.merge(m)
    for m in (a, b):
        assert m.count == 5000
        np.testing.assert_allclose(m.mean, x.mean(0), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(m.std, x.std(0), rtol=1e-9, atol=1e-15)
        np.testing.assert_array_equal(m.minimum, x.min(0))
        np.testing.assert_array_equal(m.maximum, x.max(0))
    np.testing.assert_array_equal(a.hist, b.hist)


def test_quantiles_are_per_dimension_and_close() -> None:
    g = np.random.default_rng(1)
    x = np.column_stack([g.uniform(-1, 1, 20000), g.normal(0.5, 0.1, 20000)])
    m = Moments.empty(2, -2, 2)
    m.add(x)
    q = m.quantiles()
    width = 4 / 1024
    for name, level in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
        np.testing.assert_allclose(q[name], np.quantile(x, level, axis=0), atol=2 * width)
    assert q["q50"][0] != pytest.approx(q["q50"][1], abs=0.1)  # not pooled across dims


def test_zero_variance_dimension_is_guarded() -> None:
    m = Moments.empty(3, -2, 2)
    x = np.ones((1000, 3)) * [0.1, 0.2, 0.005]
    x[:, 0] += np.linspace(0, 0.1, 1000)
    m.add(x.astype(np.float32))
    std = m.guarded_std()
    assert np.isfinite(std).all() and (std > 0).all()
    assert std[1] == 1.0 and std[2] == 1.0 and std[0] == pytest.approx(m.std[0])
    d = m.to_dict()
    assert d["zero_variance"] == [False, True, True]
    nz = Normalizer({"state": m.mean}, {"state": d["std"]})
    y = nz.apply("state", x.astype(np.float32))
    assert np.isfinite(y).all() and np.abs(y[:, 1:]).max() < 1e-6
    # a std below the floor passed in directly is guarded as well
    nz2 = Normalizer({"state": [0.0]}, {"state": [STD_FLOOR / 10]})
    assert nz2.std["state"][0] == 1.0
    # empty moments: no NaN anywhere
    e = Moments.empty(2, -1, 1)
    assert np.isfinite(e.std).all() and np.isfinite(e.guarded_std()).all()


def test_roundtrip_and_first_cut_format() -> None:
    acc = StatsAccumulator()
    for r in make_records(3, 5, seed=2):
        acc.add_record(r)
    d = json.loads(json.dumps(acc.to_dict()))
    back = StatsAccumulator.from_dict(d)
    assert back.to_dict() == acc.to_dict()
    assert set(d) >= {"episodes", "transitions", "action_split", "grasp_index_hist", "fields"}
    assert set(d["fields"]) == {"state", "delta", "delta_magnitude", "displacement"}
    # the lead's first-cut layout (sums of squares, one pooled histogram) still loads
    m = acc.fields["delta"]
    old = {"count": m.count, "mean": m.mean.tolist(), "std": m.std.tolist(),
           "min": m.minimum.tolist(), "max": m.maximum.tolist(), "quantiles": {},
           "_sum": (m.mean * m.count).tolist(),
           "_sumsq": (m.m2 + m.count * m.mean**2).tolist(),
           "_hist": m.hist.sum(0)[:256].tolist(), "_range": [m.lo, m.hi]}
    o = Moments.from_dict(old)
    np.testing.assert_allclose(o.std, m.std, rtol=1e-9)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("s") / "ds", make_records(7, [4, 6, 5, 3, 8, 2, 6],
                                                                       seed=3),
                         target_shard_bytes=10 * 900)


def test_write_time_stats_equal_on_demand(root: Path) -> None:
    stored = StatsAccumulator.from_dict(load_manifest(root).stats)
    fresh = compute_stats(root)
    assert stored.transitions == fresh.transitions == 34
    assert stored.split == fresh.split
    for k in fresh.fields:
        np.testing.assert_allclose(stored.fields[k].mean, fresh.fields[k].mean, rtol=1e-9)
        np.testing.assert_allclose(stored.fields[k].std, fresh.fields[k].std, rtol=1e-7)
        np.testing.assert_array_equal(stored.fields[k].hist, fresh.fields[k].hist)
    assert dataset_stats(root, recompute=True).transitions == 34


def test_normalizer_round_trip_on_batches(root: Path, tmp_path: Path) -> None:
    from dlo_data.torch_data import TransitionDataset, WindowDataset

    nz = Normalizer.from_dataset(root)
    assert nz.std["state"][2] == 1.0  # the fixture's z is constant: guarded
    raw = TransitionDataset(root, cache_dir=tmp_path, features=("displacement",))
    norm = TransitionDataset(root, cache_dir=tmp_path, features=("displacement",),
                             normalizer=True)
    r, n = raw[np.arange(len(raw))], norm[np.arange(len(norm))]
    assert all(torch.isfinite(v).all() for v in n.values() if v.is_floating_point())
    back = nz.denormalize({k: n[k] for k in ("state", "next_state", "displacement")})
    for k in back:
        torch.testing.assert_close(back[k], r[k], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(nz.invert("delta", n["delta"])[n["active"]], r["delta"][r["active"]])
    # normalised x/y over the whole dataset: about zero mean, unit std
    flat = n["state"].reshape(-1, 3)
    assert flat[:, :2].mean(0).abs().max() < 0.2
    w = WindowDataset(root, 2, cache_dir=tmp_path, normalizer=nz)
    wr = WindowDataset(root, 2, cache_dir=tmp_path)
    torch.testing.assert_close(nz.invert("state", w[np.arange(len(w))]["states"]),
                               wr[np.arange(len(wr))]["states"], rtol=1e-5, atol=1e-6)
    # numpy arrays, and the serialised normaliser, give the same answer
    x = r["state"][:3].numpy()
    np.testing.assert_allclose(Normalizer.from_dict(nz.to_dict()).apply("state", x),
                               n["state"][:3].numpy(), rtol=1e-5, atol=1e-6)


def test_release_train_stats_feed_the_normaliser(tmp_path: Path) -> None:
    """A release's meta/stats.json train block (merged over configs) is what normalisers use."""
    from dlo_data.torch_data import TransitionDataset

    root = write_dataset(tmp_path / "rel", make_records(4, 3, seed=9))
    train = StatsAccumulator()
    for r in make_records(2, 3, seed=10):
        train.add_record(r)
    other = StatsAccumulator()
    for r in make_records(2, 3, seed=11):
        other.add_record(r)
    (root / "meta").mkdir()
    (root / "meta" / "stats.json").write_text(json.dumps(
        {"all": {"sim": compute_stats(root).to_dict()},
         "train": {"sim": train.to_dict(), "real": other.to_dict()}}))
    both = StatsAccumulator()
    both.merge(train)
    both.merge(other)
    got = dataset_stats(root, split="train")
    assert got.transitions == 12
    np.testing.assert_allclose(got.fields["state"].mean, both.fields["state"].mean)
    ds = TransitionDataset(root, cache_dir=tmp_path / "c", normalizer=True)
    np.testing.assert_allclose(ds.normalizer.mean["state"], both.fields["state"].mean, rtol=1e-6)
    assert not np.allclose(ds.normalizer.mean["state"], compute_stats(root).fields["state"].mean)
    with pytest.raises(Exception, match="no such split; it has all, train") as err:
        dataset_stats(tmp_path / "rel", split="validation")
    assert "stats.json" in str(err.value)


def test_stats_command(root: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["stats", str(root), "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.output)
    assert rep["transitions"] == 34
    assert rep["fields"]["state"]["zero_variance"] == [False, False, True]
    assert set(rep["fields"]["displacement"]["quantiles"]) == {"q01", "q05", "q50", "q95", "q99"}
    res = runner.invoke(app, ["stats", str(root), "--recompute"])
    assert res.exit_code == 0 and "zero variance" in res.output and "delta" in res.output
    res = runner.invoke(app, ["stats", str(root / "missing")])
    assert res.exit_code != 0
