"""`export --format lerobot` streamed a block at a time: the same files as a whole-dataset pass.

The reference below is the exporter as it was before streaming (one `np.quantile` per episode
and feature, LeRobot's `aggregate_stats` formula over all episodes at once); the streamed
export must give the same per-episode statistics bit for bit, the same dataset statistics to
rounding, and frames that read back as the dataset's own, across several row groups, data
files and episode files.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dlo_data.export import lerobot as exp
from dlo_data.export.lerobot_stats import STAT_NAMES, episode_stats
from dlo_data.lerobot_format import FEATURES, QUANTILES
from dlo_data.store.oserrors import StorageError
from dlo_data.store.reader import open_dataset
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode


def reference_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """One feature over one episode, as the exporter computed it before (and LeRobot does)."""
    x2 = x.reshape(len(x), -1).astype(np.float64)
    out = {"min": x2.min(0), "max": x2.max(0), "mean": x2.mean(0), "std": x2.std(0),
           "count": np.array([len(x2)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x2, q, axis=0)
    return out


def reference_aggregate(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
    total = counts.sum()
    means = np.stack([p["mean"] for p in parts])
    mean = (means * counts[:, None]).sum(0) / total
    var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)
           * counts[:, None]).sum(0) / total
    out = {"min": np.min([p["min"] for p in parts], 0),
           "max": np.max([p["max"] for p in parts], 0), "mean": mean, "std": np.sqrt(var),
           "count": np.array([int(total)])}
    for q in QUANTILES:
        k = f"q{round(q * 100):02d}"
        out[k] = (np.stack([p[k] for p in parts]) * counts[:, None]).sum(0) / total
    return out


@pytest.mark.parametrize("dtype,dims", [(np.float32, 210), (np.int64, 1), (bool, 1),
                                        (np.float64, 8)])
def test_block_stats_equal_per_episode_stats_bit_for_bit(dtype: type, dims: int) -> None:
    rng = np.random.default_rng(3)
    lengths = np.concatenate([np.arange(1, 81), rng.integers(1, 60, 40), [57] * 30])
    rng.shuffle(lengths)
    x = (rng.standard_normal((int(lengths.sum()), dims)) * 50).astype(dtype)
    if dtype is np.float64:
        x[5, 3] = np.nan  # a NaN: that episode's quantiles are NaN, as np.quantile gives
    got = episode_stats(x, lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    for e in range(len(lengths)):
        want = reference_stats(x[starts[e] : starts[e + 1]])
        for k in STAT_NAMES:
            np.testing.assert_array_equal(got[k][e], want[k], err_msg=f"episode {e} {k}")
            if got[k].dtype.kind == "f":  # same bits, signed zeros included
                assert np.array_equal(np.signbit(got[k][e]), np.signbit(want[k]))


def test_block_stats_refuse_lengths_that_do_not_add_up() -> None:
    with pytest.raises(ValueError, match="add up"):
        episode_stats(np.zeros((5, 2)), np.array([2, 2]))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("lr") / "ds"
    rng = np.random.default_rng(8)
    with DatasetWriter(root, source={"kind": "mixed"}, write_mcap=False) as w:
        for e in range(40):
            src = "real" if e % 3 == 0 else "sim"
            w.add(random_episode(e, int(rng.integers(1, 13)), seed=2, source=src, rope_id=src))
    return root


def test_streamed_export_equals_a_whole_dataset_pass(dataset: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    # small blocks and files: 40 episodes span several row groups, data and episode files
    monkeypatch.setattr(exp, "ROW_GROUP_ROWS", 37)
    monkeypatch.setattr(exp, "DATA_FILE_MB", 0.1)
    info = exp.export_lerobot(dataset, tmp_path / "lr")
    out = tmp_path / "lr"
    data_files = sorted((out / "data").rglob("*.parquet"))
    ep_files = sorted((out / "meta" / "episodes").rglob("*.parquet"))
    assert len(data_files) >= 3 and len(ep_files) >= 3
    assert max(pq.ParquetFile(f).num_row_groups for f in data_files) >= 2
    assert not list(out.rglob(".tmp*"))  # every file renamed into place
    frames = [pq.read_table(f) for f in data_files]
    episodes = [pq.read_table(f) for f in ep_files]
    rows = [r for t in episodes for r in t.to_pylist()]
    file_of = {e: i for i, t in enumerate(episodes) for e in t.column("episode_index").to_pylist()}
    ds = open_dataset(dataset)
    assert info["total_episodes"] == len(rows) == ds.n_episodes
    assert info["total_frames"] == sum(t.num_rows for t in frames)
    assert frames[0].schema.field("observation.state").type.list_size == 210
    parts: dict[str, list[dict[str, np.ndarray]]] = {k: [] for k in FEATURES}
    for i, (row, eid) in enumerate(zip(rows, sorted(int(e) for e in ds.episode_ids))):
        assert row["episode_index"] == i
        assert row["meta/episodes/file_index"] == file_of[i]
        # the episode's frames are where its row says, whole, in one data file
        table = frames[row["data/file_index"]]
        first = table.column("index")[0].as_py()
        part = table.slice(row["dataset_from_index"] - first, row["length"])
        assert part.column("episode_index").to_pylist() == [i] * row["length"]
        ep = ds.episode(eid)
        states = np.stack(part.column("observation.state").to_numpy(zero_copy_only=False))
        np.testing.assert_array_equal(states.reshape(-1, 70, 3), ep.states)
        action = np.stack(part.column("action").to_numpy(zero_copy_only=False))
        np.testing.assert_array_equal(action[:-1, 0], ep.active[:, 0])
        np.testing.assert_array_equal(action[:-1, 5], ep.index[:, 1])
        np.testing.assert_array_equal(action[:-1, 2:4], ep.delta[:, 0])
        assert (action[-1] == 0).all() and part.column("next.done").to_pylist()[-1]
        assert part.column("dlo.timestamp").to_pylist() == ep.timestamps.tolist()
        assert part.column("dlo.is_real").to_pylist()[0] == (ep.source == "real")
        # per-episode stats: bit for bit the per-episode reference over the written frames
        for k in FEATURES:
            col = part.column(k).to_numpy(zero_copy_only=False)
            vals = np.stack(col) if col.dtype == object else col
            want = reference_stats(np.asarray(vals, dtype=np.float64))
            parts[k].append(want)
            for s in STAT_NAMES:
                np.testing.assert_array_equal(np.asarray(row[f"stats/{k}/{s}"]), want[s],
                                              err_msg=f"episode {i} {k} {s}")
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert list(stats) == list(FEATURES)
    for k in FEATURES:
        want = reference_aggregate(parts[k])
        assert list(stats[k]) == list(want)
        for s, v in want.items():
            np.testing.assert_allclose(np.asarray(stats[k][s]), v, rtol=1e-12, atol=1e-300,
                                       err_msg=f"{k} {s}")
        assert stats[k]["count"] == [info["total_frames"]]


def test_a_failed_export_leaves_nothing(dataset: Path, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(exp, "ROW_GROUP_ROWS", 50)
    calls = []

    def fail_late(values: np.ndarray, lengths: np.ndarray) -> dict[str, np.ndarray]:
        calls.append(1)
        if len(calls) > 15:  # after files were opened and row groups written
            raise OSError("disk full")
        return episode_stats(values, lengths)

    monkeypatch.setattr(exp, "episode_stats", fail_late)
    with pytest.raises(StorageError, match="lr: disk full$"):  # one line, no traceback
        exp.export_lerobot(dataset, tmp_path / "lr")
    assert list(tmp_path.iterdir()) == []


def test_export_keeps_one_decoded_shard_when_shards_come_in_order(
        dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A dataset's ids run shard by shard: the reader keeps only the shard in use. An order
    that comes back to a shard (a release's split of sim and real shards) keeps the budget."""
    seen: list[int] = []
    real = exp._keep_one_shard

    def spy(ds: object, order: list[int]) -> None:
        real(ds, order)
        seen.append(ds.source.shards.max_bytes)  # type: ignore[attr-defined]

    monkeypatch.setattr(exp, "_keep_one_shard", spy)
    exp.export_lerobot(dataset, tmp_path / "lr")
    assert seen == [0]
    ds = open_dataset(dataset)
    budget = ds.source.shards.max_bytes  # type: ignore[attr-defined]
    ds.manifest.episodes.shard[1] = 1  # as if episode 1 lay in another shard than 0 and 2
    real(ds, [int(e) for e in ds.episode_ids])
    assert ds.source.shards.max_bytes == budget > 0  # type: ignore[attr-defined]
