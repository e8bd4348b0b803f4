"""A user writes episodes and reads back identical arrays through every official reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _mcap_helpers import cloud_xyz, messages

from dlo_data import DatasetWriter, open_dataset
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset


@pytest.fixture()
def dataset(tmp_path: Path) -> tuple[Path, list]:
    root = tmp_path / "ds"
    eps = [random_episode(e, t=6 + e % 3, seed=7) for e in range(10)]
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for r in eps[:4]:
            w.add(r)
        w.commit()
        for r in eps[4:]:
            w.add(r)
    return root, eps


def test_open_dataset_round_trip(dataset):
    root, eps = dataset
    ds = open_dataset(root)
    assert ds.n_episodes == 10
    assert ds.n_transitions == sum(r.n_transitions for r in eps)
    for r in eps:
        ep = ds.episode(r.episode_id)
        np.testing.assert_array_equal(ep.states, r.states)
        np.testing.assert_array_equal(ep.active, r.active)
        np.testing.assert_array_equal(ep.index, r.index)
        np.testing.assert_array_equal(ep.delta, r.delta)
        np.testing.assert_array_equal(ep.timestamps, r.timestamps)
        np.testing.assert_allclose(ep.diagnostics["settle_time"], r.diagnostics["settle_time"])
        assert ep.states.dtype == np.float32 and ep.states.shape == (r.n_transitions + 1, 70, 3)


def test_states_are_zero_copy_views(dataset):
    root, _ = dataset
    ds = open_dataset(root)
    ep = ds.episode(5)
    assert not ep.states.flags.owndata  # a view into the Arrow buffer
    tr = next(ds.transitions())
    assert np.shares_memory(tr.state, tr.next_state)
    np.testing.assert_array_equal(tr.state[1:], tr.next_state[:-1])


def test_windows_never_cross_episodes(dataset):
    root, eps = dataset
    ds = open_dataset(root)
    k = 3
    total = 0
    for w in ds.windows(k):
        r = eps[w.episode_id]
        assert w.states.shape[1:] == (k + 1, 70, 3)
        assert w.delta.shape[1:] == (k, 2, 2)
        for j in range(w.states.shape[0]):
            np.testing.assert_array_equal(w.states[j], r.states[j : j + k + 1])
            np.testing.assert_array_equal(w.index[j], r.index[j : j + k])
        total += w.states.shape[0]
    assert total == sum(r.n_transitions - k + 1 for r in eps)


def test_pyarrow_reads_parquet_shards(dataset):
    root, eps = dataset
    by_id = {r.episode_id: r for r in eps}
    table = pq.read_table(sorted((root / "data").glob("*.parquet"))[0])
    states = table.column("state").combine_chunks().values.to_numpy().reshape(-1, 70, 3)
    eid = table.column("episode_id").to_numpy()
    step = table.column("step").to_numpy()
    for i in range(len(eid)):
        np.testing.assert_array_equal(states[i], by_id[int(eid[i])].states[int(step[i])])
    last = table.column("left_active").to_pylist()
    ends = np.r_[eid[1:] != eid[:-1], True]
    assert all((v is None) == bool(e) for v, e in zip(last, ends))


def test_hf_datasets_loads_parquet_shards(dataset, tmp_path):
    datasets = pytest.importorskip("datasets")
    root, eps = dataset
    by_id = {r.episode_id: r for r in eps}
    files = [str(p) for p in sorted((root / "data").glob("*.parquet"))]
    hf = datasets.load_dataset(
        "parquet", data_files=files, split="train", cache_dir=str(tmp_path / "hf")
    )
    assert len(hf) == sum(r.n_transitions + 1 for r in eps)
    hf = hf.with_format("numpy")
    rows = hf[:]
    states = np.asarray(rows["state"], dtype=np.float32).reshape(-1, 70, 3)
    for i, (e, s) in enumerate(zip(rows["episode_id"], rows["step"])):
        np.testing.assert_array_equal(states[i], by_id[int(e)].states[int(s)])


def test_mcap_reader_reads_same_states(dataset):
    root, eps = dataset
    by_id = {r.episode_id: r for r in eps}
    n_points = 0
    topics = set()
    for path in sorted((root / "mcap").glob("*.mcap")):
        steps: dict = {}
        clouds: dict = {}
        schemas = set()
        for schema, topic, msg, doc in messages(path):
            topics.add(topic)
            schemas.add(schema)
            if topic == "/rope/state":
                steps[msg.log_time] = (doc["episode_id"], doc["step"])
            elif topic == "/rope/points":
                clouds[msg.log_time] = cloud_xyz(doc)
        assert {"foxglove.PointCloud", "foxglove.SceneUpdate"} <= schemas
        for t, pts in clouds.items():
            e, s = steps[t]
            np.testing.assert_array_equal(pts, by_id[e].states[s])
            n_points += 1
    assert {"/rope/points", "/rope/scene", "/rope/state", "/rope/action"} <= topics
    assert n_points == sum(r.n_transitions + 1 for r in eps)


def test_fresh_dataset_validates_and_reports(dataset):
    root, eps = dataset
    report = validate_dataset(root)
    assert report.ok, [str(v) for v in report.violations]
    assert report.checked["episodes"] == len(eps)


def test_manifest_records_shards_index_and_stats(dataset):
    root, eps = dataset
    m = json.loads((root / "manifest.json").read_text())
    assert m["schema_version"] == "1.0"
    assert len(m["shards"]) == 2
    assert sum(s["rows"] for s in m["shards"]) == sum(r.n_transitions + 1 for r in eps)
    assert all(len(s["parquet"]["sha256"]) == 64 and s["mcap"]["bytes"] > 0 for s in m["shards"])
    assert sorted(m["episodes"]["id"]) == list(range(10))
    split = m["stats"]["action_split"]
    n = sum(r.n_transitions for r in eps)
    assert sum(split.values()) == n
    both = sum(int((r.active[:, 0] & r.active[:, 1]).sum()) for r in eps)
    assert split["both"] == both


def test_resume_appends_without_duplicates(dataset):
    root, eps = dataset
    with DatasetWriter(root, resume=True) as w:
        assert w.committed_episode_ids == set(range(10))
        w.add(random_episode(10, t=5, seed=7))
    ds = open_dataset(root)
    assert ds.n_episodes == 11
    assert validate_dataset(root).ok
