"""A user ingests the rig's tuple folders and gets whole, valid episodes back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import nudge, rope_state, write_chain, write_tuple

from dlo_data.ingest import IngestError, ingest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset


@pytest.fixture()
def rig(tmp_path: Path) -> tuple[Path, dict]:
    rng = np.random.default_rng(3)
    src = tmp_path / "rig"
    a = write_chain(src / "collect_000", rng, 5)
    b = write_chain(src / "collect_000", rng, 3, start=5)  # new rope shape: the chain breaks
    c = write_chain(src / "collect_001", rng, 4, rope="white")
    return src, {"a": a, "b": b, "c": c}


def test_chains_become_episodes(rig, tmp_path):
    src, made = rig
    summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert (summary.recordings_ok, summary.episodes, summary.transitions) == (2, 3, 12)
    assert not summary.rejected
    assert validate_dataset(tmp_path / "ds").ok
    ds = open_dataset(tmp_path / "ds")
    ep = ds.episode(0)
    assert ep.states.shape == (6, 70, 3)
    a = made["a"]
    np.testing.assert_allclose(ep.states[0], a[0]["s_obs"], atol=1e-6)
    np.testing.assert_allclose(ep.states[-1], a[-1]["s_next"], atol=1e-6)
    # tuple 0: hand A (left) only: delta = tgt[:2] - s_obs[link][:2]; idle right hand is clean
    assert ep.active[0].tolist() == [True, False]
    assert ep.index[0].tolist() == [a[0]["la"], 0]
    np.testing.assert_allclose(ep.delta[0, 0], a[0]["da"], atol=1e-6)
    np.testing.assert_array_equal(ep.delta[0, 1], [0.0, 0.0])
    # tuple 2: bimanual, B is the right hand
    assert ep.active[2].tolist() == [True, True]
    np.testing.assert_allclose(ep.delta[2, 1], a[2]["db"], atol=1e-6)
    m = ds.manifest
    assert [m.episodes.rope_id[i] for i in range(3)] == ["blue", "blue", "white"]
    assert m.episodes.recipe_id[2] == "collect_001"
    assert m.source["format"] == "tuples"


def test_idle_hand_encoded_as_far_target_is_flagged_and_splits(tmp_path):
    rng = np.random.default_rng(4)
    src = tmp_path / "collect_x"
    write_chain(src, rng, 2)
    s = np.load(src / "tuple_001.npz")["s_next"]
    s2 = nudge(s, rng)
    # the hand is "idle" but encoded as grasping segment 0 with a target 40 m off the table
    write_tuple(src / "tuple_002.npz", s, s2, link_a=10, tgt_a=s[10] + [0.01, 0, 0],
                link_b=0, tgt_b=[40.0, 0.0, 0.0], mode="bimanual")
    write_chain(src, rng, 2, start=3, state=s2)
    summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {"far_target": 1}
    rej = summary.rejections[0]
    assert rej.file.endswith("tuple_002.npz")
    assert "outside the workspace" in rej.message and "far target" in rej.message
    assert (summary.episodes, summary.transitions) == (2, 4)  # split at the dropped tuple
    assert validate_dataset(tmp_path / "ds").ok


def test_idle_link_with_a_finite_target_is_flagged(tmp_path):
    rng = np.random.default_rng(5)
    s = rope_state(rng)
    (tmp_path / "c").mkdir()
    write_tuple(tmp_path / "c" / "tuple_000.npz", s, nudge(s, rng), link_a=5,
                tgt_a=s[5] + [0.01, 0, 0], link_b=-1, tgt_b=[40.0, 0.0, 0.0], mode="A")
    with pytest.raises(IngestError, match=r"tuple_000\.npz.*idle.*NaN target"):
        ingest(tmp_path / "c", tmp_path / "ds", fmt="tuples", strict=True)
    assert not (tmp_path / "ds").exists()  # nothing half-written


def test_duplicated_tuples_are_dropped_and_named(tmp_path):
    rng = np.random.default_rng(6)
    src = tmp_path / "collect_d"
    write_chain(src, rng, 4)
    (src / "tuple_004.npz").write_bytes((src / "tuple_001.npz").read_bytes())
    summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {"duplicate": 1}
    assert "tuple_004.npz" in summary.rejections[0].file
    assert "duplicates tuple_001.npz" in summary.rejections[0].message
    assert (summary.episodes, summary.transitions) == (1, 4)


def test_a_repeated_command_on_a_resting_rope_is_not_a_duplicate(tmp_path):
    rng = np.random.default_rng(9)
    s = rope_state(rng)
    (tmp_path / "c").mkdir()
    for k in range(3):  # the rope did not move (e.g. the grasp slipped): same arrays each time
        write_tuple(tmp_path / "c" / f"tuple_{k:03d}.npz", s, s, link_a=4,
                    tgt_a=np.r_[s[4, :2] + 0.01, 0.05], step=np.int64(k))
    summary = ingest(tmp_path / "c", tmp_path / "ds", fmt="tuples")
    assert not summary.rejected and summary.transitions == 3


@pytest.mark.parametrize(
    ("fields", "reason", "words"),
    [
        ({"rc": 3}, "rc_nonzero", "return code 3"),
        ({"exec_a": False}, "not_executed", "not executed"),
    ],
)
def test_failed_steps_are_dropped(tmp_path, fields, reason, words):
    rng = np.random.default_rng(7)
    src = tmp_path / "collect_f"
    made = write_chain(src, rng, 3)
    t = made[1]
    write_tuple(src / "tuple_001.npz", t["s_obs"], t["s_next"], link_a=12,
                tgt_a=np.r_[t["s_obs"][12, :2] + 0.01, 0.05], **fields)
    summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {reason: 1}
    assert words in summary.rejections[0].message
    assert (summary.episodes, summary.transitions) == (2, 2)


def test_nan_state_and_corrupt_file_are_reported(tmp_path):
    rng = np.random.default_rng(8)
    src = tmp_path / "collect_n"
    made = write_chain(src, rng, 4)
    bad = made[1]["s_next"].copy()
    bad[7, 1] = np.nan
    write_tuple(src / "tuple_001.npz", made[1]["s_obs"], bad, link_a=3,
                tgt_a=np.r_[made[1]["s_obs"][3, :2], 0.05])
    (src / "tuple_003.npz").write_bytes(b"PK\x03\x04 not really a zip")
    summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {"nan_state": 1, "unreadable": 1}
    msgs = {r.reason: str(r) for r in summary.rejections}
    assert "tuple_001.npz" in msgs["nan_state"] and "non-finite" in msgs["nan_state"]
    assert "tuple_003.npz" in msgs["unreadable"]
    assert summary.transitions == 2
    assert validate_dataset(tmp_path / "ds").ok


def test_empty_folder_and_unknown_layout(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(IngestError, match="empty"):
        ingest(tmp_path / "empty", tmp_path / "ds")
    (tmp_path / "odd").mkdir()
    (tmp_path / "odd" / "notes.txt").write_text("hello")
    with pytest.raises(IngestError, match=r"odd: unknown layout"):
        ingest(tmp_path / "odd", tmp_path / "ds")
    with pytest.raises(IngestError, match="no tuples recordings found"):
        ingest(tmp_path / "odd", tmp_path / "ds", fmt="tuples")
    with pytest.raises(IngestError, match="unknown format 'csv'"):
        ingest(tmp_path / "odd", tmp_path / "ds", fmt="csv")
    assert not (tmp_path / "ds").exists()


def test_workers_give_the_same_dataset(rig, tmp_path):
    src, _ = rig
    one = ingest(src, tmp_path / "one", fmt="tuples")
    two = ingest(src, tmp_path / "two", fmt="tuples", workers=2)
    assert one.to_dict()["episodes"] == two.to_dict()["episodes"]
    a, b = open_dataset(tmp_path / "one"), open_dataset(tmp_path / "two")
    for e in range(3):
        np.testing.assert_array_equal(a.episode(e).states, b.episode(e).states)


def test_cli_prints_summary_and_fails_cleanly(rig, tmp_path):
    src, _ = rig
    run = [sys.executable, "-m", "dlo_data.cli", "ingest", str(src), "--format", "tuples",
           "--out", str(tmp_path / "ds"), "--no-progress"]
    res = subprocess.run(run, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "episodes" in res.stdout and "transitions" in res.stdout and "12" in res.stdout
    res = subprocess.run(run[:5] + ["--format", "nope", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "'--format'" in res.stderr  # typer's own choice check
    assert "'nope' is not one of 'auto', 'tuples'" in res.stderr
    assert "Traceback" not in res.stderr
