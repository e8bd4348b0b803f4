"""`--format states`: a lab points ingest at its (T+1, N, 3) state-array file, no converter
(issue 35, 'What to do', first item)."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
from _ingest_helpers import nudge, rope_state

from dlo_data.ingest import IngestError, ingest
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset

CLI = [sys.executable, "-m", "dlo_data.cli", "ingest"]

HOOK = '''
import numpy as np

def mujoco(fields, state):
    a = np.asarray(fields["action"])  # [grasped link, dx, dy] of one gripper
    return {"left_active": True, "left_index": int(a[0]), "left_delta": [a[1], a[2]]}
'''


def _trajectory(n: int = 6, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = [rope_state(rng)]
    for _ in range(n - 1):
        s.append(nudge(s[-1], rng))
    return np.stack(s)


def _schema_actions(t: int) -> dict[str, np.ndarray]:
    return {"active": np.array([[True, False]] * t),
            "index": np.array([[7, 0]] * t),
            "delta": np.tile([[0.01, -0.005], [0.0, 0.0]], (t, 1, 1))}


def test_a_state_array_file_with_schema_actions_ingests_as_it_is(tmp_path):
    states = _trajectory()
    np.savez(tmp_path / "run.npz", states=states, **_schema_actions(5),
             timestamps=np.arange(6) * 0.1 + 1766390400.0)
    summary = ingest(tmp_path / "run.npz", tmp_path / "ds", fmt="states",
                     profile=RopeProfile(source="sim"))
    assert (summary.episodes, summary.transitions) == (1, 5) and not summary.rejected
    assert validate_dataset(tmp_path / "ds").ok
    got = open_dataset(tmp_path / "ds").episode(0)
    np.testing.assert_allclose(got.states, states, atol=1e-6)
    np.testing.assert_allclose(got.delta[:, 0], [[0.01, -0.005]] * 5, atol=1e-7)
    np.testing.assert_allclose(got.timestamps, np.arange(6) * 0.1 + 1766390400.0)


def test_one_action_per_state_drops_the_last_and_hdf5_reads_the_same(tmp_path):
    states = _trajectory()
    with h5py.File(tmp_path / "run.h5", "w") as f:
        f.create_dataset("rope/pos", data=states)
        for k, v in _schema_actions(6).items():  # 6 actions for 6 states: the last leads nowhere
            f.create_dataset(k, data=v)
    summary = ingest(tmp_path / "run.h5", tmp_path / "ds", fmt="states",
                     profile=RopeProfile(states_key="rope/pos"))
    assert summary.transitions == 5
    np.testing.assert_allclose(open_dataset(tmp_path / "ds").episode(0).states, states,
                               atol=1e-6)


def test_motion_capture_markers_in_mm_with_targets(tmp_path):
    """13 markers in mm, a target per step: units and resampling as for every layout."""
    n = 13
    x = np.linspace(0.0, 600.0, n)
    s0 = np.stack([x, np.zeros(n), np.full(n, 5.0)], axis=1)
    states = np.stack([s0 + [3.0 * k, 0.0, 0.0] for k in range(4)])
    target = np.full((3, 2, 3), np.nan)
    target[:, 0] = [s[12] + [3.0, 0.0, 40.0] for s in states[:3]]
    np.savez(tmp_path / "mocap.npz", states=states, active=np.array([[True, False]] * 3),
             index=np.array([[12, -1]] * 3), target=target)
    prof = RopeProfile(units="mm", resample=True, segment_length=0.6 / 69)
    summary = ingest(tmp_path / "mocap.npz", tmp_path / "ds", fmt="states", profile=prof)
    assert summary.transitions == 3 and not summary.rejected
    got = open_dataset(tmp_path / "ds").episode(0)
    assert got.index[0, 0] == 69  # marker 12 of 13 is the far end of the 70 points
    np.testing.assert_allclose(got.delta[:, 0], [[0.003, 0.0]] * 3, atol=1e-6)
    assert validate_dataset(tmp_path / "ds").ok


def test_a_foreign_action_array_through_a_hook_on_the_command_line(tmp_path):
    states = _trajectory()
    actions = np.tile([7.0, 0.01, -0.005], (5, 1))
    np.savez(tmp_path / "run.npz", qpos=states, ctrl=actions)
    (tmp_path / "hook.py").write_text(HOOK)
    res = subprocess.run(
        [*CLI, str(tmp_path / "run.npz"), "--format", "states", "--out", str(tmp_path / "ds"),
         "--states-key", "qpos", "--actions-key", "ctrl", "--source", "sim",
         "--action-hook", f"{tmp_path / 'hook.py'}:mujoco", "--json", "--no-progress"],
        capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["transitions"] == 5
    got = open_dataset(tmp_path / "ds").episode(0)
    assert got.index[:, 0].tolist() == [7] * 5
    np.testing.assert_allclose(got.delta[:, 0], [[0.01, -0.005]] * 5, atol=1e-7)


def test_a_bad_state_in_the_array_splits_and_names_its_row(tmp_path):
    states = _trajectory(8)
    states[4, 10, 2] = -0.002
    np.savez(tmp_path / "run.npz", states=states, **_schema_actions(7))
    summary = ingest(tmp_path / "run.npz", tmp_path / "ds", fmt="states")
    assert summary.rejected == {"below_table": 1}
    rej = summary.rejections[0]
    assert rej.file == f"{tmp_path / 'run.npz'}:states" and rej.frame == 4
    assert (summary.episodes, summary.transitions) == (2, 5)


@pytest.mark.parametrize(("arrays", "words"), [
    ({"states": np.zeros((4, 70))}, r"states has shape \(4, 70\), expected \(T\+1, N, 3\)"),
    ({"pos": np.zeros((4, 70, 3))}, "no 'states' array .*--states-key"),
    ({"states": "S"}, "no rope action: give active .*--action-hook"),
    ({"states": "S", "active": np.ones((2, 2), bool), "index": np.zeros((2, 2), int),
      "delta": np.zeros((2, 2, 2))}, "active has 2 rows for 6 states"),
    ({"states": "S", "timestamps": np.zeros(3), **_schema_actions(5)},
     r"timestamps has shape \(3,\), expected \(6,\)"),
])
def test_malformed_state_files_are_one_clear_error(tmp_path, arrays, words):
    arrays = {k: (_trajectory() if isinstance(v, str) else v) for k, v in arrays.items()}
    np.savez(tmp_path / "run.npz", **arrays)
    with pytest.raises(IngestError, match=words):
        ingest(tmp_path / "run.npz", tmp_path / "ds", fmt="states", strict=True)
    assert not (tmp_path / "ds").exists()


def test_a_file_of_another_type_is_one_line_not_an_hdf5_error(tmp_path):
    """`--format states` on a .txt said 'reading HDF5 needs h5py' on two lines (2026-12-22)."""
    src = tmp_path / "afile.txt"
    src.write_text("not arrays\n")
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "dlo_data.cli", "ingest", str(src), "--format",
                          "states", "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert "afile.txt" in line and ".npz" in line and "h5py" not in line
    assert not out.exists()
