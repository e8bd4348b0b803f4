"""A user ingests ALOHA/ACT HDF5 episodes (raw and JPEG-compressed) that carry depth."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from _ingest_helpers import (
    ordering_invariant_error,
    rendered_episode,
    write_aloha_episode,
)

from dlo_data.ingest import IngestError, ingest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset


@pytest.fixture()
def ep():
    return rendered_episode()


@pytest.mark.parametrize("compress", [False, True])
def test_aloha_episodes_become_episodes(ep, tmp_path, compress):
    src = tmp_path / "aloha"
    src.mkdir()
    write_aloha_episode(src / "episode_0.hdf5", ep, compress=compress)
    write_aloha_episode(src / "episode_1.hdf5", ep, compress=compress)
    summary = ingest(src, tmp_path / "ds", rope="white")
    assert summary.format == "aloha-hdf5"
    assert (summary.recordings_ok, summary.episodes, summary.transitions) == (2, 2, 6)
    assert validate_dataset(tmp_path / "ds").ok
    ds = open_dataset(tmp_path / "ds")
    got = ds.episode(1)
    for k in range(4):
        assert ordering_invariant_error(got.states[k], ep.states[k]) < 0.005
    np.testing.assert_allclose(got.timestamps, [0.0, 0.04, 0.08, 0.12])  # frames 0,2,4,6 @ 50 Hz
    assert got.active[1].tolist() == [True, True]
    np.testing.assert_allclose(got.delta[1, 1], [0.0, 0.012], atol=1e-7)
    assert ds.manifest.episodes.recipe_id[1] == "episode_1.hdf5"


def test_without_depth_says_depth_or_states_are_needed(ep, tmp_path):
    p = write_aloha_episode(tmp_path / "episode_0.hdf5", ep, depth=False)
    with pytest.raises(IngestError, match=r"episode_0.hdf5, frame 0: camera 'cam_high' has no "
                                          r"depth .* depth aligned to colour, or the states"):
        ingest(p, tmp_path / "ds", fmt="aloha-hdf5", strict=True)


def test_joint_space_action_is_not_the_rope_action(ep, tmp_path):
    p = write_aloha_episode(tmp_path / "episode_0.hdf5", ep, rope_action=False)
    summary = ingest(p, tmp_path / "ds", fmt="aloha-hdf5")
    assert summary.episodes == 0
    assert "/action is the joint-space command" in summary.skipped[0][1]
    assert "episode_0.rope_action.json" in summary.skipped[0][1]


def test_given_states_need_no_perception(tmp_path):
    rng = np.random.default_rng(2)
    from _ingest_helpers import nudge, rope_state

    s = [rope_state(rng)]
    for _ in range(4):
        s.append(nudge(s[-1], rng))
    p = tmp_path / "episode_0.hdf5"
    with h5py.File(p, "w") as f:
        f.create_dataset("rope_state", data=np.stack(s))
        g = f.create_group("rope_action")
        g.create_dataset("active", data=np.array([[True, False]] * 4))
        g.create_dataset("index", data=np.array([[3, -1]] * 4))
        tgt = np.full((4, 2, 3), np.nan)
        tgt[:, 0] = [[x[3, 0] + 0.01, x[3, 1], 0.05] for x in s[:4]]
        g.create_dataset("target", data=tgt)
    summary = ingest(p, tmp_path / "ds", fmt="aloha-hdf5")
    assert summary.transitions == 4
    got = open_dataset(tmp_path / "ds").episode(0)
    np.testing.assert_allclose(got.delta[:, 0], [[0.01, 0.0]] * 4, atol=1e-6)
    np.testing.assert_allclose(got.states, np.stack(s), atol=1e-6)


def test_counts_disagree_and_corrupt_file(ep, tmp_path):
    p = write_aloha_episode(tmp_path / "episode_0.hdf5", ep)
    with h5py.File(p, "a") as f:
        del f["rope_action/frame"]
        f["rope_action"].create_dataset("frame", data=np.arange(0, 7, 3))  # 3 frames, 3 actions
    with pytest.raises(IngestError, match=r"3 frames but 3 actions in .*/rope_action"):
        ingest(p, tmp_path / "ds", fmt="aloha-hdf5", strict=True)
    bad = tmp_path / "episode_9.hdf5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    with pytest.raises(IngestError, match=r"episode_9.hdf5: cannot open HDF5 file"):
        ingest(bad, tmp_path / "ds", fmt="aloha-hdf5", strict=True)
