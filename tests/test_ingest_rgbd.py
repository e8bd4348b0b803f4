"""A user ingests raw RGB-D episode folders; perception turns rendered frames into states."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import (
    ordering_invariant_error,
    rendered_episode,
    write_rgbd_episode,
)

from dlo_data.ingest import IngestError, ingest
from dlo_data.ingest.images import encode_png
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset


@pytest.fixture()
def ep():
    return rendered_episode()


def _ingest_one(folder: Path, out: Path, **kw):
    return ingest(folder, out, fmt="rgbd", **kw)


@pytest.mark.parametrize("jpeg", [False, True])
def test_rgbd_folder_becomes_an_episode(ep, tmp_path, jpeg):
    folder = write_rgbd_episode(tmp_path / "rec" / "episode_000", ep, jpeg=jpeg)
    summary = ingest(tmp_path / "rec", tmp_path / "ds", rope="blue")  # layout auto-detected
    assert summary.format == "rgbd"
    assert (summary.episodes, summary.transitions, summary.frames) == (1, 3, 4)
    assert validate_dataset(tmp_path / "ds").ok
    got = open_dataset(tmp_path / "ds").episode(0)
    for k in range(4):
        assert ordering_invariant_error(got.states[k], ep.states[k]) < 0.005
    np.testing.assert_allclose(got.delta[0, 0], [0.01, -0.005], atol=1e-7)
    assert got.active[0].tolist() == [True, False] and got.active[1].tolist() == [True, True]
    np.testing.assert_allclose(got.timestamps, [0.0, 0.5, 1.0, 1.5])
    assert folder.name == "episode_000"


def test_rig_frames_jsonl_targets_become_deltas(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep, actions="rig")
    summary = _ingest_one(folder, tmp_path / "ds")
    assert summary.transitions == 3
    got = open_dataset(tmp_path / "ds").episode(0)
    np.testing.assert_allclose(got.delta[1], [[0.01, -0.005], [0.0, 0.012]], atol=2e-3)
    np.testing.assert_allclose(got.timestamps, [1.0, 3.0, 5.0, 7.0])


def test_rig_indices_set_the_end_order(ep, tmp_path):
    """The rig counted segments from the other end than perception picks: states follow the rig."""
    from _ingest_helpers import RenderedEpisode

    mirrored = RenderedEpisode(ep.camera, [s[::-1].copy() for s in ep.states], ep.colors,
                               ep.depths, ep.actions)
    folder = write_rgbd_episode(tmp_path / "ep", mirrored, actions="rig")
    _ingest_one(folder, tmp_path / "ds")
    ds = open_dataset(tmp_path / "ds")
    got = ds.episode(0)
    for k in range(4):  # point i is the rig's segment i, not merely the same curve
        assert np.median(np.linalg.norm(got.states[k] - mirrored.states[k], axis=1)) < 0.005
    np.testing.assert_allclose(got.delta[1], [[0.01, -0.005], [0.0, 0.012]], atol=2e-3)
    assert ds.manifest.episode_meta["0"]["end_order"] == "targets (reversed)"


def test_rig_frames_taken_while_moving_are_skipped(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep, actions="rig")
    rows = [json.loads(x) for x in (folder / "frames.jsonl").read_text().splitlines()]
    moving = {**rows[1], "rest": False, "t": 2.0}  # a frame between rest frames 0 and 1
    for r in rows:
        r["rest"] = True
    rows.insert(1, moving)
    (folder / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    names = sorted((folder / "color").iterdir())
    for k in range(len(names) - 1, 0, -1):  # shift frames 1.. up by one to make room
        names[k].rename(folder / "color" / f"{k + 1:06d}.png")
        (folder / "depth" / names[k].name).rename(folder / "depth" / f"{k + 1:06d}.png")
    (folder / "color" / "000001.png").write_bytes(encode_png(ep.colors[2]))
    (folder / "depth" / "000001.png").write_bytes(encode_png(ep.depths[2]))
    summary = _ingest_one(folder, tmp_path / "ds")
    assert (summary.transitions, summary.frames) == (3, 4)
    got = open_dataset(tmp_path / "ds").episode(0)
    assert ordering_invariant_error(got.states[1], ep.states[1]) < 0.005
    np.testing.assert_allclose(got.timestamps, [1.0, 3.0, 5.0, 7.0])


def test_joint_space_frames_jsonl_is_refused(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep, actions="rig")
    rows = [json.loads(x) for x in (folder / "frames.jsonl").read_text().splitlines()]
    for r in rows:
        for k in ("tgtA", "tgtB", "linkA", "linkB"):
            r.pop(k, None)
    (folder / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    with pytest.raises(IngestError, match="frames.jsonl.*joint-space.*not the rope action"):
        _ingest_one(folder, tmp_path / "ds", strict=True)


def test_missing_depth(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep)
    (folder / "depth" / "000002.png").unlink()
    summary = _ingest_one(folder, tmp_path / "ds")
    assert summary.rejected == {"missing_depth": 1, "isolated_frame": 1}  # frame 3 alone
    assert "000002.png" in str(summary.rejections[0]) and "frame 2" in str(summary.rejections[0])
    assert (summary.episodes, summary.transitions) == (1, 1)  # frames 0-1; frame 3 counted
    for p in (folder / "depth").iterdir():
        p.unlink()
    (folder / "depth").rmdir()
    with pytest.raises(IngestError, match=r"ep, frame 0: no depth/ folder"):
        _ingest_one(folder, tmp_path / "ds2", strict=True)


def test_depth_of_another_size(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep)
    (folder / "depth" / "000001.png").write_bytes(encode_png(ep.depths[1][::2, ::2].copy()))
    summary = _ingest_one(folder, tmp_path / "ds")
    assert summary.episodes == 0 and len(summary.skipped) == 1
    msg = summary.skipped[0][1]
    assert "000001.png, frame 1" in msg and "depth is 320x240 but colour is 640x480" in msg
    assert not (tmp_path / "ds").exists()  # every recording skipped: no empty dataset left


@pytest.mark.parametrize(
    ("scale", "words"),
    [(None, "no depth_scale"), (0.0001, "depth_scale 0.0001 m per count looks wrong"),
     (5.0, "outside")],
)
def test_wrong_or_missing_depth_scale(ep, tmp_path, scale, words):
    folder = write_rgbd_episode(tmp_path / "ep", ep)
    cam = json.loads((folder / "camera.json").read_text())
    if scale is None:
        del cam["depth_scale"]
    else:
        cam["depth_scale"] = scale
    (folder / "camera.json").write_text(json.dumps(cam))
    with pytest.raises(IngestError, match=words):
        _ingest_one(folder, tmp_path / "ds", strict=True)
    assert not (tmp_path / "ds").exists()


def test_corrupt_image(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep)
    good = (folder / "color" / "000003.png").read_bytes()
    (folder / "color" / "000003.png").write_bytes(good[: len(good) // 3])
    summary = _ingest_one(folder, tmp_path / "ds")
    assert summary.rejected == {"corrupt_image": 1}
    assert "000003.png, frame 3: corrupt image" in str(summary.rejections[0])
    assert summary.transitions == 2
    assert validate_dataset(tmp_path / "ds").ok


def test_frame_and_action_counts_disagree(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep)
    lines = (folder / "actions.jsonl").read_text().splitlines()
    (folder / "actions.jsonl").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(IngestError, match=r"4 frames but 2 actions in .*actions.jsonl"):
        _ingest_one(folder, tmp_path / "ds", strict=True)


def test_non_monotonic_time_stamps(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep)
    (folder / "timestamps.txt").write_text("0.0\n0.5\n0.4\n1.5\n")
    with pytest.raises(IngestError, match=r"000002.png, frame 2: time stamps are not increasing"):
        _ingest_one(folder, tmp_path / "ds", strict=True)


def test_nan_state_from_perception_is_rejected(ep, tmp_path, monkeypatch):
    from dlo_data.ingest import perceive_frames as pf

    folder = write_rgbd_episode(tmp_path / "ep", ep)
    real = pf.FrameTrack.perceive  # a recording's frames go through its track

    def nan_on_frame_1(self, color, depth, camera, *, file="", frame=None, moved_m=None):
        seen = real(self, color, depth, camera, file=file, frame=frame, moved_m=moved_m)
        if frame == 1:
            pts = seen.points.copy()
            pts[5] = np.nan
            return pf.Perceived(pts, seen.quality, seen.status, seen.reason)
        return seen

    monkeypatch.setattr(pf.FrameTrack, "perceive", nan_on_frame_1)
    summary = _ingest_one(folder, tmp_path / "ds")
    assert summary.rejected == {"nan_state": 1, "isolated_frame": 1}  # frame 0 left alone
    assert "000001.png, frame 1: state has non-finite values" in str(summary.rejections[0])


def test_camera_without_table_transform(ep, tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", ep)
    cam = json.loads((folder / "camera.json").read_text())
    del cam["T_table_from_camera"]
    (folder / "camera.json").write_text(json.dumps(cam))
    with pytest.raises(IngestError, match=r"camera.json: camera model lacks T_table_from_camera"):
        _ingest_one(folder, tmp_path / "ds", strict=True)


def test_cli_ingests_then_validates_and_strict_fails_cleanly(ep, tmp_path):
    import subprocess
    import sys

    good = write_rgbd_episode(tmp_path / "src" / "ep_good", ep)
    bad = write_rgbd_episode(tmp_path / "src" / "ep_bad", ep)
    (bad / "timestamps.txt").write_text("0\n1\n1\n2\n")
    cli = [sys.executable, "-m", "dlo_data.cli"]
    res = subprocess.run([*cli, "ingest", str(tmp_path / "src"), "--format", "rgbd", "--out",
                          str(tmp_path / "ds"), "--rope", "blue"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "1 ingested, 1 skipped of 2" in res.stdout
    assert "ep_bad" in res.stdout and "frame 2: time stamps are not increasing" in res.stdout
    assert res.stdout.count("time stamps are not increasing") == 1  # no bar off a terminal
    res = subprocess.run([*cli, "validate", str(tmp_path / "ds")], capture_output=True, text=True)
    assert res.returncode == 0 and "OK" in res.stdout
    res = subprocess.run([*cli, "ingest", str(tmp_path / "src"), "--out", str(tmp_path / "ds2"),
                          "--strict", "--no-progress"], capture_output=True, text=True)
    assert res.returncode == 2 and "time stamps are not increasing" in res.stderr
    assert "Traceback" not in res.stderr
    assert good.is_dir()


@pytest.mark.parametrize("field, value", [
    ("right_active", "false"), ("right_active", "true"), ("left_active", 2),
    ("left_index", 3.7), ("left_index", "3"),
])
def test_action_fields_are_parsed_strictly(field, value):
    from dlo_data.ingest.errors import IngestError
    from dlo_data.ingest.rgbd import parse_schema_rows

    row = {"left_active": True, "left_index": 3, "left_delta": [0.01, 0.0],
           "right_active": False, "right_index": 0, "right_delta": [0.0, 0.0]}
    ok = parse_schema_rows([dict(row)], "actions.jsonl")[0]
    assert ok.left.active and not ok.right.active
    with pytest.raises(IngestError, match=field) as err:
        parse_schema_rows([row, {**row, field: value}], "actions.jsonl")
    assert err.value.frame == 1 and "actions.jsonl" in str(err.value)
