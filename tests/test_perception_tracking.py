"""Tracking across frames (issue 22): a recording is a sequence and the previous accepted state
is the prior. It keeps the end order when the rope turns, settles crossings that geometry cannot,
fails a frame that cannot follow the track (reported, its neighbours kept) and restarts a track
that was wrong. Single images keep the per-frame path."""

from __future__ import annotations

import numpy as np
import pytest
from _ingest_helpers import random_state, write_rgbd_episode

from dlo_data.ingest import perceive_frames as pf
from dlo_data.perception.tracking import jump_m, jump_problem, plausible_move_m

pytest.importorskip("cv2")
pytest.importorskip("skimage")


def _line(n: int = 70, x0: float = -0.2, y: float = 0.0) -> np.ndarray:
    return np.column_stack([np.linspace(x0, x0 + 0.4, n), np.full(n, y), np.zeros(n)])


def test_jump_is_order_invariant_and_widens_with_the_gap():
    a = _line()
    assert jump_m(a[::-1], a) == 0.0
    b = a + [0.0, 0.2, 0.0]
    assert jump_m(b, a) == pytest.approx(0.2)
    assert "jumps 200 mm" in jump_problem(b, a, 0.02, 1, previous_frame=4)
    assert "frame 4" in jump_problem(b, a, 0.02, 1, previous_frame=4)
    assert jump_problem(b, a, 0.02, steps=8) == ""  # 8 actions of 2 cm + slack reach 0.21 m
    assert plausible_move_m(0.02, 8) == pytest.approx(0.21)
    assert jump_problem(b, None, 0.02) == ""  # the single-image path: nothing to agree with
    # the recorded actions' own moves bound it when known: 14 cm of hand moves + slack < 20 cm
    assert "recorded actions since move a hand 140 mm" in jump_problem(b, a, 0.25, moved_m=0.14)
    assert jump_problem(b, a, 0.01, moved_m=0.155) == ""  # 15.5 cm + slack reach 20 cm


def test_a_different_lay_in_the_same_place_is_a_jump():
    """Every point of a rope at rest moves at most about the hand's move: a trace of another lay
    of the rope around the same centre fails even where its median point moved little."""
    a = _line()
    bent = a.copy()
    bent[:15, 1] += np.linspace(0.2, 0.0, 15)  # one end swung 20 cm, the rest in place
    assert np.median(np.linalg.norm(bent - a, axis=1)) == 0.0
    assert jump_problem(bent, a, 0.25, moved_m=0.0) != ""  # no hand moved: only 5 cm slack
    assert jump_problem(bent, a, 0.25, moved_m=0.15) == ""  # a 15 cm pull explains it


LEG_A, LEG_B = 30, 150  # pixels of rope before and after the loop


def _ribbon(half_angle_deg: float) -> np.ndarray:
    """Pixel path (u, v) of a rope with one lopsided loop whose legs cross at the neck."""
    a = np.radians(half_angle_deg)
    neck = np.array([240.0, 300.0])
    up, down = np.array([np.sin(a), -np.cos(a)]), np.array([np.sin(a), np.cos(a)])
    h0, h1 = np.arctan2(up[1], up[0]), np.arctan2(down[1], down[0])
    turn = (h1 - h0) % (2 * np.pi) - 2 * np.pi
    heading = np.concatenate([np.full(150, h0), h0 + turn * np.linspace(0, 1, 400) ** 2,
                              np.full(60, h0 + turn)])
    loop = np.cumsum(np.column_stack([np.cos(heading), np.sin(heading)]), axis=0) + neck
    loop -= (loop[-1] - neck) * np.linspace(0, 1, len(loop))[:, None]  # close at the neck
    ta, tb = np.linspace(0, 1, LEG_A)[:, None], np.linspace(0, 1, LEG_B)[:, None]
    return np.concatenate([neck - up * LEG_A * (1 - ta), loop, neck + down * LEG_B * tb[1:]])


def test_prior_settles_crossings_only_where_geometry_does_not(monkeypatch):
    """At a crossing the pairing of least bending wins unless the pairings bend alike; there the
    previous frame's state decides (PRIOR_WEIGHT: radians per rope width of disagreement)."""
    import cv2

    from dlo_data.perception import centreline as cl
    from dlo_data.perception.profile import CentrelineSpec

    path = _ribbon(40)
    mask = np.zeros((480, 480), np.uint8)
    cv2.polylines(mask, [np.round(path).astype(np.int32)], False, 1, 8)
    mask = mask.astype(bool)
    k0, k1 = LEG_A, len(path) - (LEG_B - 1)
    wrong = np.concatenate([path[:k0], path[k0:k1][::-1], path[k1:]])  # the loop walked backwards
    spec = CentrelineSpec()

    def dist(line, ref):
        return cl.prior_distance_px(line.points[:, ::-1], ref[:, ::-1])

    free = cl.trace_centreline(mask, spec)
    assert free.ok and free.n_crossings == 1 and dist(free, path) < 2.0 < 20.0 < dist(free, wrong)
    # a prior that agrees changes nothing; one that disagrees cannot overrule a clear crossing
    for prior in (path, wrong):
        got = cl.trace_centreline(mask, spec, prior_uv=prior)
        assert got.prior_decided == 0 and dist(got, path) < 2.0
    # where the prior outweighs the bending (as it does when pairings bend alike), it decides
    monkeypatch.setattr(cl, "PRIOR_WEIGHT", 50.0)
    got = cl.trace_centreline(mask, spec, prior_uv=wrong)
    assert got.ok and got.prior_decided == 1 and dist(got, wrong) < 2.0


def _render(state, camera, seed):
    return pf.render_frame(state, camera, seed=seed)


@pytest.mark.slow
def test_track_fails_only_the_wrong_frame_and_keeps_one_end_order():
    rng = np.random.default_rng(3)
    camera = pf.preset_camera("d435")
    start = random_state(rng)
    step = np.array([0.008, 0.004, 0.0])
    truth = [start + k * step for k in range(6)]
    other = random_state(np.random.default_rng(11))  # a different rope lay: a wrong trace
    assert jump_m(other, truth[2]) > 0.06
    frames = [_render(s, camera, seed=k) for k, s in enumerate(truth)]
    frames[3] = _render(other, camera, seed=3)
    track = pf.FramePerceiver("default").track(max_step_m=0.01)
    seen = [track.perceive(c, d, camera, file="seq", frame=k) for k, (c, d) in enumerate(frames)]
    assert seen[3].status == "fail" and seen[3].jumped and "frame 2" in seen[3].reason
    good = [k for k in range(6) if k != 3]
    assert all(seen[k].status != "fail" for k in good), [seen[k].reason for k in good]
    assert track.counts == {"accepted": 5, "jumped": 1}
    # one end order through the whole recording, across the rejected frame
    direct = [np.linalg.norm(seen[k].points[0] - truth[k][0]) for k in good]
    reverse = [np.linalg.norm(seen[k].points[0] - truth[k][-1]) for k in good]
    assert all(d < 0.01 for d in direct) or all(r < 0.01 for r in reverse), (direct, reverse)
    for k in good:
        assert jump_m(seen[k].points, truth[k]) < 0.01
    # the same wrong frame on its own (the per-frame path) is not a tracking failure
    alone = pf.FramePerceiver("default").perceive(*frames[3], camera, None, frame=3)
    assert alone.status != "fail" and not alone.jumped


def _turning(rng: np.random.Generator, camera, n: int, deg: float) -> list[np.ndarray]:
    """A rope turned about its centre, frame by frame, through the point where its two ends have
    the same table x: per frame, the end of smaller x (numbered first) changes there."""
    from dlo_data.perception.robustness import _in_view

    for _ in range(50):
        s = random_state(rng)
        centre = s[:, :2].mean(axis=0)
        e = s[-1, :2] - s[0, :2]
        a0 = np.pi / 2 - np.arctan2(e[1], e[0]) - np.radians(deg) * (n - 1) / 2
        out = []
        for k in range(n):
            a = a0 + np.radians(deg) * k
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            t = s.copy()
            t[:, :2] = (s[:, :2] - centre) @ rot.T + centre * 0.3
            out.append(t)
        if all(_in_view(camera, t) for t in out):
            return out
    raise RuntimeError("no turning rope fits the view")


@pytest.mark.slow
def test_end_order_stays_with_the_track_when_the_rope_turns():
    from dlo_data.perception.camera import CameraModel

    camera = CameraModel.preset("d435", height_m=1.0)  # the rope turned along y fits the view
    truth = _turning(np.random.default_rng(5), camera, 5, 4.0)
    assert (truth[0][0, 0] < truth[0][-1, 0]) != (truth[-1][0, 0] < truth[-1][-1, 0])
    frames = [_render(s, camera, seed=20 + k) for k, s in enumerate(truth)]
    alone = pf.FramePerceiver("default")
    track = alone.track(max_step_m=0.05)

    def first_end(points, k):  # 0: the truth's point 0 comes first, 1: its last point
        return int(np.linalg.norm(points[0] - truth[k][0]) > np.linalg.norm(points[0]
                                                                               - truth[k][-1]))

    per_frame = [first_end(alone.perceive(c, d, camera, frame=k).points, k)
                 for k, (c, d) in enumerate(frames)]
    tracked = []
    for k, (c, d) in enumerate(frames):
        got = track.perceive(c, d, camera, frame=k)
        assert got.status != "fail", got.reason
        tracked.append(first_end(got.points, k))
    assert len(set(per_frame)) == 2, per_frame  # the per-frame path flips (it must, to test)
    assert len(set(tracked)) == 1, tracked  # the track never does


@pytest.mark.slow
def test_a_wrong_first_state_does_not_reject_the_rest_of_the_recording():
    """The track starts on a wrong state (another lay): the next frame jumps and fails, the one
    after agrees with it, so the track restarts from the true rope and keeps it."""
    rng = np.random.default_rng(8)
    camera = pf.preset_camera("d435")
    start = random_state(rng)
    truth = [start + [0.005 * k, 0.0, 0.0] for k in range(4)]
    other = random_state(np.random.default_rng(12))
    assert jump_m(other, truth[1]) > 0.1
    frames = [_render(other, camera, seed=40)] + [_render(s, camera, seed=41 + k)
                                                  for k, s in enumerate(truth[1:])]
    track = pf.FramePerceiver("default").track(max_step_m=0.01)
    seen = [track.perceive(c, d, camera, frame=k) for k, (c, d) in enumerate(frames)]
    assert [s.status == "fail" for s in seen] == [False, True, False, False]
    assert track.counts["reacquired"] == 1 and track.frame == 3
    assert jump_m(seen[3].points, truth[3]) < 0.01


@pytest.mark.slow
def test_ingest_skips_a_wrong_frame_and_keeps_the_recording(tmp_path):
    """Through `dlo-data ingest`: a frame showing another lay (2 cm actions between frames) is
    reported as track_jump; the frames around it are stored as two episodes in one end order."""
    from _ingest_helpers import rendered_episode

    from dlo_data.ingest import ingest
    from dlo_data.perception.robustness import turned
    from dlo_data.store.reader import open_dataset
    from dlo_data.validate import validate_dataset

    ep = rendered_episode(n_frames=6)
    other = turned(ep.states[2], 35.0)  # the rope's lay turned: a wrong trace
    assert jump_m(other, ep.states[1]) > 0.1
    ep.colors[2], ep.depths[2] = _render(other, ep.camera, seed=77)
    summary = ingest(write_rgbd_episode(tmp_path / "ep", ep), tmp_path / "ds", fmt="rgbd")
    assert summary.recordings_ok == 1, summary.to_dict()
    assert dict(summary.rejected) == {"track_jump": 1}, summary.to_dict()
    assert any("frame 2" in str(r) and "jumps" in str(r) for r in summary.rejections)
    assert (summary.episodes, summary.transitions) == (2, 1 + 2)  # frames 0-1 and 3-5
    assert validate_dataset(tmp_path / "ds").ok
    ds = open_dataset(tmp_path / "ds")
    firsts = [ds.episode(i).states[0] for i in range(2)]
    for got, k in zip(firsts, (0, 3)):
        assert np.linalg.norm(got[0] - ep.states[k][0]) < 0.01  # the same end first in both
