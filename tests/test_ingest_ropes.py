"""Ropes that are not 70 x 10 mm: other lengths, point counts, units, table heights, actions."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import write_chain

from dlo_data.ingest import IngestError, ingest
from dlo_data.ingest.rope_geometry import resample_arc
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.store.reader import open_dataset

CLI = [sys.executable, "-m", "dlo_data.cli"]


def _rope_mm(length_mm: float, n: int, z_mm: float = 0.0, radius_mm: float = 2000.0):
    """n markers from end to end of a rope of `length_mm` lying on a gentle arc, in mm."""
    theta = np.linspace(-0.5, 0.5, n) * length_mm / radius_mm
    pts = np.stack([radius_mm * np.sin(theta), radius_mm * (1 - np.cos(theta)),
                    np.full(n, z_mm)], axis=1)
    chord = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    return pts, chord


def _write_mocap_rig(folder: Path, length_mm: float, n: int, z_mm: float = 0.0,
                     steps: int = 3) -> tuple[list[np.ndarray], float]:
    """A tuple folder in millimetres with n points per state; returns the states and the
    resampled segment length in metres."""
    folder.mkdir(parents=True)
    s, poly = _rope_mm(length_mm, n, z_mm)
    states = [s]
    for k in range(steps):
        s2 = s + [5.0, -3.0, 0.0]
        link = (2 * k + 1) % n
        np.savez(folder / f"tuple_{k:03d}.npz", s_obs=s, s_next=s2,
                 tgtA=s[link] + [5.0, -3.0, 50.0], tgtB=np.full(3, np.nan),
                 linkA=np.int64(link), linkB=np.int64(-1), mode="A", rope="mocap")
        states.append(s2)
        s = s2
    return states, poly / 1000.0 / 69


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True)


def test_a_1m_rope_with_13_markers_in_mm_ingests_and_validates(tmp_path):
    states, seg = _write_mocap_rig(tmp_path / "mocap" / "run_0", 1030.0, 13)
    out = tmp_path / "ds"
    res = _cli("ingest", str(tmp_path / "mocap"), "--format", "tuples", "--out", str(out),
               "--no-progress", "--units", "mm", "--resample", "--segment-length", f"{seg:.6f}",
               "--spacing-tolerance", "0.02", "--rope", "mocap-1m")
    assert res.returncode == 0, res.stderr
    res = _cli("validate", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    ds = open_dataset(out)
    assert ds.manifest.rules["segment_length"] == pytest.approx(seg, abs=1e-6)
    assert ds.manifest.source["rope"]["units"] == "mm"
    ep = ds.episode(0)
    assert ep.states.shape == (4, 70, 3)
    expect = resample_arc(states[0] / 1000.0)
    np.testing.assert_allclose(ep.states[0], expect, atol=1e-6)
    spacing = np.linalg.norm(np.diff(ep.states[0], axis=0), axis=1)
    assert np.allclose(spacing, seg, rtol=0.01)
    # marker 1 of 13 sits at 1/12 of the rope: resampled point round(69/12) = 6
    assert ep.index[0, 0] == 6
    np.testing.assert_allclose(ep.delta[0, 0], (states[0][1, :2] + [5.0, -3.0]) / 1000.0
                               - expect[6, :2], atol=1e-6)
    assert ds.manifest.episodes.rope_id[0] == "mocap-1m"


def test_a_30cm_rope_with_10_points_below_the_table_via_a_profile(tmp_path):
    _, seg = _write_mocap_rig(tmp_path / "short" / "run_0", 300.0, 10, z_mm=-3.0)
    profile = tmp_path / "short.toml"
    profile.write_text(f'name = "short"\nunits = "mm"\nresample = true\nz_offset = 0.003\n'
                       f'source = "sim"\nsegment_length = {seg:.7f}\n'
                       'spacing_tolerance = 0.02\n')
    out = tmp_path / "ds"
    res = _cli("ingest", str(tmp_path / "short"), "--format", "tuples", "--out", str(out),
               "--no-progress", "--rope-profile", str(profile))
    assert res.returncode == 0, res.stderr
    assert _cli("validate", str(out)).returncode == 0
    ds = open_dataset(out)
    assert ds.manifest.source["kind"] == "sim" and ds.manifest.episodes.source == ["sim"]
    assert ds.manifest.episodes.rope_id == ["short"]
    assert float(ds.episode(0).states[..., 2].min()) == pytest.approx(0.0, abs=1e-7)

    # the same rope without the offset: the message names the z bound and the option
    res = _cli("ingest", str(tmp_path / "short"), "--format", "tuples", "--out",
               str(tmp_path / "ds2"), "--no-progress", "--rope-profile", str(profile),
               "--z-offset", "0")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "below_table" in res.stderr and "table_z_min = -0.001 m" in res.stderr
    assert "--z-offset" in res.stderr and "nothing ingested" in res.stderr
    assert not (tmp_path / "ds2").exists()


def test_wrong_point_count_and_millimetres_get_hints(tmp_path):
    _write_mocap_rig(tmp_path / "mocap" / "run_0", 1030.0, 13)
    base = ["ingest", str(tmp_path / "mocap"), "--format", "tuples", "--no-progress"]
    res = _cli(*base, "--out", str(tmp_path / "a"))
    assert res.returncode == 2
    assert "13 points" in res.stderr and "pass --resample" in res.stderr
    assert res.stderr.count("  rejected (bad_shape)") == 3  # the first few reasons, printed
    res = _cli(*base, "--out", str(tmp_path / "b"), "--resample")
    assert res.returncode == 2
    assert "look like millimetres: pass --units mm" in res.stderr
    res = _cli(*base, "--out", str(tmp_path / "c"), "--resample", "--units", "mm",
               "--spacing-tolerance", "0.02")
    assert res.returncode == 2  # spacing 14.9 mm against the 10 mm +/- 2 % rule
    assert "spacing" in res.stderr and "--segment-length 0.0149" in res.stderr


def test_rejection_reasons_printed_and_manifest_details_bounded(tmp_path):
    rng = np.random.default_rng(41)
    src = tmp_path / "rig" / "collect_0"
    write_chain(src, rng, 2)
    for k in range(25):  # 25 copies of the first tuple: 25 duplicates
        (src / f"tuple_{100 + k}.npz").write_bytes((src / "tuple_000.npz").read_bytes())
    res = _cli("ingest", str(tmp_path / "rig"), "--format", "tuples", "--out",
               str(tmp_path / "ds"), "--no-progress")
    assert res.returncode == 0, res.stderr
    assert "collect_0: 25 rejected, 1 episodes kept" in res.stderr
    assert res.stderr.count("rejected (duplicate)") == 3 and "... and 22 more" in res.stderr
    ev = open_dataset(tmp_path / "ds").manifest.events["rejected:duplicate"]
    assert ev["count"] == 25 and len(ev["details"]) == 20


HOOK = '''
def to_rope(fields, state):
    seg, dx, dy = (float(v) for v in fields["push"])
    if seg < 0:
        return None
    if seg > 100:
        raise ValueError("no such segment")
    return {"left_active": True, "left_index": int(seg), "left_delta": [dx, dy]}
'''


def test_action_hook_maps_a_foreign_action(tmp_path):
    (tmp_path / "hook.py").write_text(HOOK)
    rng = np.random.default_rng(42)
    made = write_chain(tmp_path / "rig" / "c", rng, 5)
    pushes = [[4, 0.01, 0.0], [9, 0.0, -0.02], [-1, 0, 0], [12, 0.005, 0.005], [200, 0, 0]]
    for k, (m, push) in enumerate(zip(made, pushes)):
        np.savez(tmp_path / "rig" / "c" / f"tuple_{k:03d}.npz", s_obs=m["s_obs"],
                 s_next=m["s_next"], push=np.array(push, dtype=np.float64))
    profile = RopeProfile(action_hook=f"{tmp_path / 'hook.py'}:to_rope")
    s = ingest(tmp_path / "rig", tmp_path / "ds", fmt="tuples", profile=profile)
    assert s.rejected == {"hook_dropped": 1, "hook_error": 1}
    assert "no such segment" in next(r.message for r in s.rejections
                                     if r.reason == "hook_error")
    assert (s.episodes, s.transitions) == (2, 3)
    ep = open_dataset(tmp_path / "ds").episode(0)
    assert ep.index[:, 0].tolist() == [4, 9] and not ep.active[:, 1].any()
    np.testing.assert_allclose(ep.delta[1, 0], [0.0, -0.02], atol=1e-7)
    with pytest.raises(IngestError, match="--action-hook .* cannot be loaded"):
        ingest(tmp_path / "rig", tmp_path / "x", fmt="tuples",
               profile=RopeProfile(action_hook="no_such_module_xyz:f"))
    with pytest.raises(IngestError, match="--action-hook applies to the tuples, rgbd, states"):
        ingest(tmp_path / "rig", tmp_path / "x", fmt="aloha-hdf5", profile=profile)


def test_bad_profiles_are_named(tmp_path):
    p = tmp_path / "p.json"
    p.write_text(json.dumps({"units": "furlong"}))
    with pytest.raises(IngestError, match=r"p\.json: units 'furlong'"):
        RopeProfile.load(p)
    p.write_text(json.dumps({"segment_lenght": 0.01}))
    with pytest.raises(IngestError, match="unknown keys segment_lenght"):
        RopeProfile.load(p)
    res = _cli("ingest", str(tmp_path), "--out", str(tmp_path / "o"), "--rope-profile", str(p))
    assert res.returncode == 2 and "unknown keys" in res.stderr and "Traceback" not in res.stderr
