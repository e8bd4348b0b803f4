"""A recording whose table is not at z = 0 (a motion-capture room frame, table top 760 mm up)
used to be stored as a rope floating 0.77 m over the table without a word; it is kept, with a
note naming --z-offset (key z_offset) in the closing table, --json and the manifest."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from dlo_data.ingest import ingest
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.store.reader import open_dataset

CLI = [sys.executable, "-m", "dlo_data.cli", "ingest"]


def _take(tmp_path, height_mm: float):
    n, t = 13, 6
    m = np.zeros((t, n, 3))
    m[:, :, 0] = 900 + 50.0 * np.arange(n) + 2.0 * np.arange(t)[:, None]
    m[:, :, 1] = -250
    m[:, :, 2] = height_mm
    path = tmp_path / "take.npz"
    np.savez(path, markers=m, active=np.array([[True, False]] * (t - 1)),
             index=np.array([[12, 0]] * (t - 1)),
             delta=np.tile([[2.0, 0.0], [0.0, 0.0]], (t - 1, 1, 1)))
    return path


def test_a_rope_far_above_z0_is_kept_with_a_note_naming_z_offset(tmp_path):
    path = _take(tmp_path, 770.0)
    r = subprocess.run([*CLI, str(path), "--format", "states", "--out", str(tmp_path / "ds"),
                        "--states-key", "markers", "--units", "mm", "--resample",
                        "--segment-length", str(0.6 / 69), "--json", "--no-progress"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["transitions"] == 5
    (note,) = [n for n in doc["notes"] if n["kind"] == "table_height"]
    assert note["recording"] == "take.npz"
    assert "770 mm above z = 0" in note["message"]
    assert "--z-offset -0.770" in note["message"] and "z_offset" in note["message"]
    event = open_dataset(tmp_path / "ds").manifest.events["note:table_height"]
    assert event["count"] == 1 and event["details"][0]["message"] == note["message"]


def test_the_closing_table_says_it_and_a_table_at_z0_has_no_note(tmp_path):
    path = _take(tmp_path, 770.0)
    prof = RopeProfile(states_key="markers", units="mm", resample=True,
                       segment_length=0.6 / 69)
    s = ingest(path, tmp_path / "a", fmt="states", profile=prof)
    assert "note take.npz:" in s.table() and "--z-offset" in s.table()
    s = ingest(path, tmp_path / "b", fmt="states",
               profile=RopeProfile(states_key="markers", units="mm", resample=True,
                                   segment_length=0.6 / 69, z_offset=-0.765))
    assert not s.notes and "note" not in s.table()


def test_recorded_states_keep_the_recordings_end_order_not_perceptions(tmp_path):
    """A state-array file's points are the lab's own: its episodes said end_order 'perception'."""
    path = _take(tmp_path, 5.0)
    ingest(path, tmp_path / "ds", fmt="states", profile=RopeProfile(
        states_key="markers", units="mm", resample=True, segment_length=0.6 / 69))
    meta = open_dataset(tmp_path / "ds").manifest.episode_meta["0"]
    assert meta["end_order"] == "recording"


def test_a_segment_length_left_at_the_default_gets_a_note_with_the_measured_one(tmp_path):
    """13 markers 50 mm apart resampled to 70: 8.70 mm, not the default 10 mm rule."""
    path = _take(tmp_path, 5.0)
    s = ingest(path, tmp_path / "a", fmt="states", profile=RopeProfile(
        states_key="markers", units="mm", resample=True))
    (note,) = [m for _, k, m in s.notes if k == "segment_length"]
    assert "8.70 mm" in note and "--segment-length 0.0086956" in note
    s = ingest(path, tmp_path / "b", fmt="states", profile=RopeProfile(
        states_key="markers", units="mm", resample=True, segment_length=0.6 / 69))
    assert not s.notes
