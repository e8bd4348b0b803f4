"""A user ingests a LeRobot v3 dataset whose frames carry colour and depth image features."""

from __future__ import annotations

import numpy as np
import pytest
from _ingest_helpers import ordering_invariant_error, rendered_episode, write_lerobot_dataset

from dlo_data.ingest import IngestError, ingest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset


def test_lerobot_episodes_become_episodes(tmp_path):
    ep = rendered_episode()
    src = write_lerobot_dataset(tmp_path / "lr", ep, n_episodes=2)
    summary = ingest(src, tmp_path / "ds")
    assert summary.format == "lerobot"
    assert (summary.recordings_ok, summary.episodes, summary.transitions) == (2, 2, 6)
    assert validate_dataset(tmp_path / "ds").ok
    ds = open_dataset(tmp_path / "ds")
    got = ds.episode(1)
    for k in range(4):
        assert ordering_invariant_error(got.states[k], ep.states[k]) < 0.005
    np.testing.assert_allclose(got.timestamps, np.arange(4, dtype=np.float32) / 30.0, atol=1e-6)
    np.testing.assert_allclose(got.delta[1, 1], [0.0, 0.012], atol=1e-6)
    assert ds.manifest.episodes.recipe_id[1] == "episode_000001"


def test_lerobot_without_depth(tmp_path):
    ep = rendered_episode()
    src = write_lerobot_dataset(tmp_path / "nodepth", ep, n_episodes=1, depth=False)
    with pytest.raises(IngestError, match=r"info.json, frame 0: no depth image feature"):
        ingest(src, tmp_path / "ds", fmt="lerobot", strict=True)


def test_lerobot_colour_video_with_depth_images(tmp_path):
    pytest.importorskip("av", reason="video features are decoded only when PyAV is installed")
    ep = rendered_episode()
    src = write_lerobot_dataset(tmp_path / "video", ep, n_episodes=2, video=True)
    assert list((src / "videos").rglob("*.mp4"))
    summary = ingest(src, tmp_path / "ds", fmt="lerobot")
    assert (summary.episodes, summary.transitions) == (2, 6), summary.skipped
    got = open_dataset(tmp_path / "ds").episode(1)  # second episode: from_timestamp 8/30 s
    for k in range(4):
        assert ordering_invariant_error(got.states[k], ep.states[k]) < 0.005


def test_round_trip_through_our_own_lerobot_export(tmp_path):
    """dlo-data export --format lerobot, then ingest: the same states, actions and times."""
    from _ingest_helpers import write_chain

    from dlo_data.export.lerobot import export_lerobot

    rng = np.random.default_rng(12)
    write_chain(tmp_path / "rig" / "collect_0", rng, 5)
    ingest(tmp_path / "rig", tmp_path / "ds", fmt="tuples")
    export_lerobot(tmp_path / "ds", tmp_path / "lr")
    summary = ingest(tmp_path / "lr", tmp_path / "back")
    assert (summary.format, summary.episodes, summary.transitions) == ("lerobot", 1, 5)
    a, b = open_dataset(tmp_path / "ds").episode(0), open_dataset(tmp_path / "back").episode(0)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.active, b.active)
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_allclose(a.delta, b.delta, atol=1e-7)
    np.testing.assert_allclose(a.timestamps, b.timestamps)
    assert validate_dataset(tmp_path / "back").ok


def test_sim_stays_sim_through_export_and_ingest(tmp_path):
    """A dataset of sim and real episodes, exported to LeRobot and ingested again: each episode
    keeps its source (the export's `dlo.is_real` feature), not the ingest's default `real`."""
    from dlo_data.export.lerobot import export_lerobot
    from dlo_data.store.writer import DatasetWriter
    from dlo_data.synthetic import random_episode

    with DatasetWriter(tmp_path / "ds", source={"kind": "mixed"}, write_mcap=False) as w:
        for e in range(4):
            w.add(random_episode(e, 5, seed=4, source="sim" if e % 2 == 0 else "real"))
    export_lerobot(tmp_path / "ds", tmp_path / "lr")
    ingest(tmp_path / "lr", tmp_path / "back")
    a, b = open_dataset(tmp_path / "ds"), open_dataset(tmp_path / "back")
    assert [a.episode(int(e)).source for e in a.episode_ids] == ["sim", "real", "sim", "real"]
    assert [b.episode(int(e)).source for e in b.episode_ids] == ["sim", "real", "sim", "real"]
