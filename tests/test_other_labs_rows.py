"""Obi-style rows (N, 117): length | 10 feature points | ... | two end-effector poses | ...
ingest from the file as it is (issue 35, 'Done when', third kind): `--states-columns` names the
point columns of a (T+1, C) row array, the hook gets the raw row; no converter script."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from dlo_data.ingest import IngestError, from_arrays, ingest
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset

CLI = [sys.executable, "-m", "dlo_data.cli", "ingest"]

HOOK = '''
import numpy as np

def obi(fields, state):
    row = np.asarray(fields["action"])          # the whole recorded row
    pose = row[61:68]                            # left end effector x, y, z, quaternion
    now, nxt = fields["rows"], fields["rows_next"]   # the 10 feature points, metres
    i = int(np.argmin(np.linalg.norm(state[:, :2] - pose[:2], axis=1)))
    return {"left_active": True, "left_index": i,
            "left_delta": (nxt[1, :2] - now[1, :2]).tolist()}
'''


def _rows(n: int = 8) -> np.ndarray:
    """n rows of 117: length, 10 points, 10 velocities, two poses, two twists, 10 points next."""
    seg = 0.5 / 9
    out = []
    for t in range(n):
        pts = np.zeros((10, 3))
        pts[:, 0] = -0.25 + seg * np.arange(10) + 0.002 * t
        pts[:, 2] = 0.01
        nxt = pts + [0.002, 0, 0]
        out.append(np.concatenate([[0.5], pts.ravel(), np.zeros(30), pts[1], [0, 0, 0, 1],
                                   pts[8], [0, 0, 0, 1], np.zeros(12), nxt.ravel()]))
    return np.array(out)


def test_a_row_array_needs_states_columns_and_the_message_names_it(tmp_path):
    np.save(tmp_path / "obi.npy", _rows())
    with pytest.raises(IngestError, match=r"states_columns.*--states-columns"):
        ingest(tmp_path / "obi.npy", tmp_path / "ds", fmt="states", strict=True,
               profile=RopeProfile(resample=True))


def test_obi_rows_ingest_through_the_cli_with_columns_and_a_hook(tmp_path):
    rows = _rows()
    np.save(tmp_path / "obi_rope.npy", rows)
    (tmp_path / "hooks.py").write_text(HOOK)
    seg = 0.5 / 69
    r = subprocess.run([*CLI, str(tmp_path / "obi_rope.npy"), "--format", "states", "--out",
                        str(tmp_path / "ds"), "--states-key", "rows", "--states-columns", "1:31",
                        "--actions-key", "rows", "--resample", "--segment-length", str(seg),
                        "--source", "sim", "--measured-by", "simulation", "--action-hook",
                        f"{tmp_path / 'hooks.py'}:obi", "--no-progress"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert validate_dataset(tmp_path / "ds").ok
    ep = open_dataset(tmp_path / "ds").episode(0)
    assert ep.states.shape == (8, 70, 3)
    pts = rows[:, 1:31].reshape(-1, 10, 3)
    np.testing.assert_allclose(ep.states[:, 0], pts[:, 0], atol=1e-6)
    np.testing.assert_allclose(ep.states[:, -1], pts[:, -1], atol=1e-6)
    np.testing.assert_allclose(ep.delta[:, 0], [[0.002, 0.0]] * 7, atol=1e-6)
    assert set(ep.index[:, 0].tolist()) == {int(round(69 / 9))}


def test_states_columns_from_arrays_and_bad_columns(tmp_path):
    rows = _rows()
    (tmp_path / "hooks.py").write_text(HOOK)
    from_arrays(tmp_path / "ds", rows, name="obi", states_key="rows", states_columns="1:31",
                actions_key="rows", resample=True, segment_length=0.5 / 69, source="sim",
                action_hook=f"{tmp_path / 'hooks.py'}:obi")
    assert open_dataset(tmp_path / "ds").manifest.n_transitions == 7
    for bad, why in (("1:30", "multiple of 3"), ("31:1", "START:STOP"), ("a:b", "START:STOP"),
                     ("1:301", r"\(8, 117\).*at least 301")):
        np.save(tmp_path / "obi.npy", rows)
        with pytest.raises(IngestError, match=why):
            if bad == "1:301":
                ingest(tmp_path / "obi.npy", tmp_path / f"x{bad}", fmt="states", strict=True,
                       profile=RopeProfile(states_columns=bad))
            else:
                RopeProfile(states_columns=bad)
