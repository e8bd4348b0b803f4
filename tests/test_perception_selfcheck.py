"""Self-checks that keep a wrong state from being stored as ok (issue 22, point 1 and 'what to
build'): a stripe of table texture about the rope's length, and a strip twice the rope's width,
are refused; a real rope on strong wood grain passes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dlo_data.perception import CameraModel, Perceiver, PerceptionProfile
from dlo_data.perception.render import Scene, render
from dlo_data.perception.resample import point_errors, resample

cv2 = pytest.importorskip("cv2")
pytest.importorskip("skimage")

CAM = CameraModel.preset("d435")
S = np.linspace(0, 0.69, 70)
STATE = resample(np.column_stack([S - 0.345, 0.05 * np.sin(5 * S), np.full(70, 0.005)]), 70)


def _empty_table():
    f = render(STATE[:2] + np.array([5.0, 5.0, 0.0]), CAM, Scene(), seed=3)  # rope out of view
    return f.color.copy(), f.depth.copy()


def _strip(width_px: int) -> np.ndarray:
    uv, _ = CAM.project(STATE)
    m = np.zeros((CAM.height, CAM.width), np.uint8)
    cv2.polylines(m, [np.round(uv).astype(np.int32)], False, 1, width_px)
    return m > 0


def test_a_flat_stripe_of_rope_length_is_never_ok():
    color, depth = _empty_table()
    stripe = _strip(9)
    color[stripe] = (60, 45, 30)  # a dark grain line where a rope could be
    res = Perceiver("default").perceive(color, depth, CAM)
    assert res.quality.status == "fail"  # the height cue drops it from the mask
    base = PerceptionProfile.load("default")
    no_gate = dataclasses.replace(base, segmentation=dataclasses.replace(
        base.segmentation, table_flat_m=0.0))
    res = Perceiver(no_gate).perceive(color, depth, CAM)
    assert res.quality.flat_share > 0.9
    assert res.quality.status == "fail" and "flat on the table" in res.quality.reason


def test_a_strip_twice_the_rope_width_is_refused():
    color, depth = _empty_table()
    strip = _strip(2 * 9)
    color[strip] = (30, 40, 120)
    depth[strip] -= 10  # raised like a rope: only its width is wrong
    res = Perceiver("default").perceive(color, depth, CAM)
    assert res.quality.width_ratio > 1.8
    assert res.quality.status == "fail" and "width" in res.quality.reason


def test_rope_on_strong_wood_grain_passes_the_checks():
    scene = Scene(table_color=(0.62, 0.45, 0.28), grain=0.6, grain_period_m=0.01,
                  rope_color=(0.04, 0.04, 0.04), texture_seed=7)
    f = render(STATE, CAM, scene, seed=5)
    res = Perceiver("default").perceive(f.color, f.depth, CAM)
    assert res.quality.status == "ok", res.quality.reason
    assert 0.7 < res.quality.width_ratio < 1.4 and res.quality.flat_share < 0.05
    assert point_errors(res.points.astype(float), STATE).max() < 0.01



def test_shallow_crossing_near_an_end_keeps_each_strand_straight():
    """Frame 4 of the robustness set (seed 0): a white rope on strong oak grain whose end crosses
    the rope at a shallow angle. The strands share a stretch of skeleton between two Y junctions;
    the pairing at the second Y was a tie and went the wrong way (75 mm off, stored as ok)."""
    from dlo_data.perception.robustness import robustness_frames

    rf = list(robustness_frames(5, seed=0))[4]
    res = Perceiver("default").perceive(rf.frame.color, rf.frame.depth, rf.camera)
    err = point_errors(res.points.astype(float), rf.rope.state.astype(float))
    assert res.quality.status == "ok" and res.quality.n_crossings >= 1
    assert err.max() < 0.01, f"{err.max() * 1000:.0f} mm"
