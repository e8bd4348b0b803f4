"""Other labs' rope data (issue 35): action bounds a user can set, one bad state splits instead
of dropping a recording, and every rejection reason explained in stdout, --json and the manifest.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from _ingest_helpers import nudge, rope_state, write_chain, write_tuple

from dlo_data.ingest import IngestError, ingest
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.store.manifest import load_manifest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset

CLI = [sys.executable, "-m", "dlo_data.cli", "ingest"]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args, "--no-progress"], capture_output=True, text=True)


def _chain_with_targets(folder: Path, rng: np.random.Generator, offsets: list[list[float]],
                        *, lift: float = 0.0) -> None:
    """Tuples whose hand A target is s_obs[5] + offset (a 3-vector, metres)."""
    folder.mkdir(parents=True)
    s = rope_state(rng)
    s[:, 2] += lift
    for k, off in enumerate(offsets):
        s2 = nudge(s, rng)
        write_tuple(folder / f"tuple_{k:03d}.npz", s, s2, link_a=5,
                    tgt_a=np.r_[s[5, :2], 0.05] + np.asarray(off), mode="A")
        s = s2


# --- item 1: bounds a user can set, named in their messages --------------------------------
def test_a_long_move_names_max_move_and_no_idle_hand_guess(tmp_path):
    _chain_with_targets(tmp_path / "c", np.random.default_rng(1), [[0.01, 0, 0], [0.4, 0, 0],
                                                                   [0.01, 0, 0]])
    summary = ingest(tmp_path / "c", tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {"far_move": 1}
    msg = summary.rejections[0].message
    assert "0.400 m" in msg and "max_move = 0.25 m" in msg and "--max-move" in msg
    assert "idle" not in msg  # a 0.4 m move says nothing of an idle hand
    # the same data with the bound set by a profile key, and by the option
    prof = tmp_path / "long.toml"
    prof.write_text("max_move = 0.5\n")
    kept = ingest(tmp_path / "c", tmp_path / "ds2", fmt="tuples",
                  profile=RopeProfile.load(prof))
    assert not kept.rejected and kept.transitions == 3
    assert validate_dataset(tmp_path / "ds2").ok
    res = _cli(str(tmp_path / "c"), "--format", "tuples", "--out", str(tmp_path / "ds3"),
               "--max-move", "0.5", "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["transitions"] == 3


def test_a_move_beyond_the_writer_delta_bound_is_kept_when_max_move_allows_it(tmp_path):
    """A max_move over the permissive 1 m delta rule raises the rule too: no step ingest keeps
    is refused by the writer afterwards (that would drop the whole recording)."""
    _chain_with_targets(tmp_path / "c", np.random.default_rng(2), [[0.6, 0.6, 0]] * 2)
    summary = ingest(tmp_path / "c", tmp_path / "ds", fmt="tuples",
                     profile=RopeProfile(max_move=1.5, target_xy_max=3.0))
    assert not summary.skipped and summary.transitions == 2
    assert validate_dataset(tmp_path / "ds").ok


def test_target_bounds_name_their_keys(tmp_path):
    _chain_with_targets(tmp_path / "xy", np.random.default_rng(3), [[0.0, 1.5, 0.0]])
    with pytest.raises(IngestError) as e:
        ingest(tmp_path / "xy", tmp_path / "ds", fmt="tuples", strict=True)
    msg = str(e.value)
    assert "target_xy_max = 1 m" in msg and "--target-xy-max" in msg and "idle" not in msg
    ok = ingest(tmp_path / "xy", tmp_path / "ds", fmt="tuples",
                profile=RopeProfile(target_xy_max=2.0, max_move=2.0))
    assert ok.transitions == 1
    # a target 0.8 m above a rope lying on the table: the height bound, no --z-offset hint
    _chain_with_targets(tmp_path / "z", np.random.default_rng(4), [[0.0, 0.0, 0.75]])
    got = ingest(tmp_path / "z", tmp_path / "dz", fmt="tuples")
    assert got.rejected == {"target_height": 1}
    msg = got.rejections[0].message
    assert "[target_z_min, target_z_max] = [-0.05, 0.5] m" in msg
    assert "--target-z-max" in msg and "--z-offset" not in msg and "idle" not in msg


def test_z_offset_is_suggested_only_when_the_rope_is_off_the_table_too(tmp_path):
    _chain_with_targets(tmp_path / "c", np.random.default_rng(5), [[0.0, 0.0, 0.75]], lift=0.7)
    with pytest.raises(IngestError, match=r"the rope itself lies \+0\.705 m.*--z-offset -0\.705"):
        ingest(tmp_path / "c", tmp_path / "ds", fmt="tuples", strict=True)


def test_a_far_placeholder_target_still_suggests_an_idle_hand(tmp_path):
    _chain_with_targets(tmp_path / "c", np.random.default_rng(6), [[40.0, 0.0, 0.0]])
    with pytest.raises(IngestError, match="an idle hand encoded as a far target"):
        ingest(tmp_path / "c", tmp_path / "ds", fmt="tuples", strict=True)


@pytest.mark.parametrize(("text", "words"), [
    ("max_move = 0\n", "max_move must be > 0"),
    ("target_z_min = 1.0\n", "target_z_min (1) must be below target_z_max (0.5)"),
    ('target_xy_max = "far"\n', "target_xy_max must be a finite number"),
])
def test_bad_bounds_are_named(tmp_path, text, words):
    prof = tmp_path / "p.toml"
    prof.write_text(text)
    with pytest.raises(IngestError, match=words.replace("(", r"\(").replace(")", r"\)")):
        RopeProfile.load(prof)


# --- item 2: one bad state splits the episode, reported with its file ----------------------
def _chain_with_a_low_point(folder: Path, n: int = 6, bad: int = 3) -> None:
    """n chained tuples; tuple `bad`'s s_next (and so tuple bad+1's s_obs) has one point 2 mm
    under the table."""
    write_chain(folder, np.random.default_rng(7), n)
    low = np.load(folder / f"tuple_{bad:03d}.npz")
    s_next = low["s_next"].copy()
    s_next[10, 2] = -0.002
    for k, key in ((bad, "s_next"), (bad + 1, "s_obs")):
        with np.load(folder / f"tuple_{k:03d}.npz") as z:
            arrays = dict(z)
        arrays[key] = s_next
        np.savez(folder / f"tuple_{k:03d}.npz", **arrays)


def test_one_state_under_the_table_splits_the_recording_instead_of_dropping_it(tmp_path):
    _chain_with_a_low_point(tmp_path / "collect_0")
    summary = ingest(tmp_path / "collect_0", tmp_path / "ds", fmt="tuples")
    assert not summary.skipped
    assert summary.rejected == {"below_table": 2}
    assert (summary.episodes, summary.transitions) == (2, 4)  # tuples 0-2 and 5
    first, second = summary.rejections
    assert first.file.endswith("tuple_003.npz") and first.message.startswith("s_next:")
    assert "z = -2.00 mm" in first.message and "--table-z-min" in first.message
    assert second.file.endswith("tuple_004.npz")
    assert "s_obs is tuple_003.npz's s_next" in second.message
    assert validate_dataset(tmp_path / "ds").ok
    ds = open_dataset(tmp_path / "ds")
    assert [ds.episode(e).n_transitions for e in range(2)] == [3, 1]


def test_a_bad_state_of_a_state_recording_splits_with_its_row(tmp_path):
    rng = np.random.default_rng(8)
    s = [rope_state(rng)]
    for _ in range(6):
        s.append(nudge(s[-1], rng))
    states = np.stack(s)
    states[3, 0, 2] = -0.002  # frame 3: one end 2 mm under the table
    p = tmp_path / "episode_0.hdf5"
    with h5py.File(p, "w") as f:
        f.create_dataset("rope_state", data=states)
        g = f.create_group("rope_action")
        g.create_dataset("active", data=np.array([[True, False]] * 6))
        g.create_dataset("index", data=np.array([[3, 0]] * 6))
        g.create_dataset("delta", data=np.tile([[0.01, 0.0], [0.0, 0.0]], (6, 1, 1)))
    summary = ingest(p, tmp_path / "ds", fmt="aloha-hdf5")
    assert summary.rejected == {"below_table": 1}
    rej = summary.rejections[0]
    assert rej.file == f"{p}:/rope_state" and rej.frame == 3
    assert (summary.episodes, summary.transitions) == (2, 4)  # frames 0-2 and 4-6
    assert validate_dataset(tmp_path / "ds").ok


def test_every_rejection_reason_is_explained_in_stdout_json_and_manifest(tmp_path):
    src = tmp_path / "collect_0"
    _chain_with_a_low_point(src)
    s = np.load(src / "tuple_005.npz")["s_next"]
    write_tuple(src / "tuple_006.npz", s, nudge(s, np.random.default_rng(9)), link_a=5,
                tgt_a=np.r_[s[5, :2] + [0.0, 1.5], 0.05], mode="A")
    res = _cli(str(src), "--format", "tuples", "--out", str(tmp_path / "ds"))
    assert res.returncode == 0, res.stderr
    assert "below_table (2): a point below table_z_min" in res.stdout
    assert "far_target (1): a commanded target outside the table's workspace" in res.stdout
    assert "e.g. " in res.stdout and "tuple_003.npz: s_next:" in res.stdout
    res = _cli(str(src), "--format", "tuples", "--out", str(tmp_path / "ds2"), "--json")
    doc = json.loads(res.stdout)
    why = doc["rejected_reasons"]
    assert set(why) == {"below_table", "far_target"} == set(doc["rejected"])
    assert why["far_target"]["count"] == 1 and "--target-xy-max" in why["far_target"]["meaning"]
    assert why["below_table"]["example"]["file"].endswith("tuple_003.npz")
    events = load_manifest(tmp_path / "ds2").events
    assert "table_z_min" in events["rejected:below_table"]["meaning"]
    assert events["rejected:far_target"]["count"] == 1
    assert "target_xy_max" in events["rejected:far_target"]["meaning"]
