"""The depth check of a trace's crossings (perception/crossings.py, issue 37).

Each check is fed a dense chain (~1 px apart) and the measured surface heights along it, built
here so that the answer is known: a figure-eight-like path crossing itself once, with the upper
strand raised a diameter where it crosses (as a rope lying on itself is).
"""

from __future__ import annotations

import numpy as np
import pytest

from dlo_data.perception.crossings import (
    check_crossings,
    off_mask_run,
    raised_blobs,
    unexplained_blobs,
    unwalked_mask,
)
from dlo_data.perception.profile import QualitySpec
from dlo_data.perception.quality import FrameQuality, assess

R = 0.005  # rope radius (m)
W = 8.0  # rope width in pixels


def _loop_chain() -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Right, down, left, then up across the first run: the chain (1 px apart) crosses itself
    at right angles at (200, 100). Returns the chain, the arc position (px) of each point and
    the indices of both passes of the crossing."""
    corners = np.array([[100, 100], [300, 100], [300, 200], [200, 200], [200, 0]], float)
    pts = [np.linspace(a, b, int(np.hypot(*(b - a))), endpoint=False)
           for a, b in zip(corners[:-1], corners[1:])]
    uv = np.concatenate(pts + [corners[-1:]])
    return uv, np.arange(len(uv), dtype=float), (100, 500)


def _heights(n: int, upper: tuple[int, int], lower: tuple[int, int]) -> np.ndarray:
    """A lying rope's top (2 r) everywhere; the upper pass raised (to 4 r at the crossing,
    a diameter over ~35 mm, as synthetic.random_rope raises it); the lower pass occluded."""
    h = np.full(n, 2 * R)
    i = np.arange(n)
    c, half = upper
    h += 2 * R * np.clip(1 - np.abs(i - c) / half, 0, 1)
    c, half = lower
    h[np.abs(i - c) < half] = np.nan
    return h


def test_a_consistent_crossing_passes():
    uv, _, (p, q) = _loop_chain()
    h = _heights(len(uv), upper=(p, 25), lower=(q, 6))
    rep = check_crossings(uv, h, W, R)
    assert rep.n_crossings >= 1
    assert not rep.problems, rep.problems


def test_a_crossing_with_no_strand_on_top_is_doubtful():
    uv, _, _ = _loop_chain()
    h = np.full(len(uv), 2 * R)  # everything lies flat: the trace crosses where no rope does
    rep = check_crossings(uv, h, W, R)
    assert any("no strand on top" in p for p in rep.problems)


def test_a_strand_changing_level_through_its_crossing_is_doubtful():
    """Upper strand's one side joined to the lower strand's other side: the first pass is
    raised before the crossing only, the second pass after it only."""
    uv, _, (p, q) = _loop_chain()
    n = len(uv)
    h = np.full(n, 2 * R)
    i = np.arange(n)
    h[(i > p - 25) & (i <= p)] = 4 * R
    h[(i >= q) & (i < q + 25)] = 4 * R
    rep = check_crossings(uv, h, W, R)
    assert any("changes level" in x for x in rep.problems), rep.problems


def test_a_raised_patch_without_a_crossing_is_doubtful():
    """A strand lying on another that the trace walked as if flat (a rope end on a strand):
    depth of a camera looking straight down at 0.70 m, a horizontal rope 8 px wide."""
    from dlo_data.perception.camera import CameraModel

    cam = CameraModel.preset("d435", height_m=0.70)
    mask = np.zeros((cam.height, cam.width), bool)
    mask[236:245, 100:540] = True
    top = np.where(mask, 2 * R, 0.0)
    top[236:245, 300:330] = 4 * R  # a strand's top on another strand
    depth = np.round((0.70 - top) / cam.depth_scale).astype(np.uint16)
    uv = np.column_stack([np.arange(100.0, 540.0), np.full(440, 240.0)])
    blobs = raised_blobs(depth, cam, mask, R, W)
    assert len(blobs) == 1 and abs(blobs[0][0] - 314.5) < 3
    rep = check_crossings(uv, np.full(len(uv), 2 * R), W, R)
    assert any("no crossing" in x for x in unexplained_blobs(blobs, uv, rep, W))
    top[236:245, 300:330] = 12 * R  # far higher than a strand on a strand: a lifted stretch
    depth = np.round((0.70 - top) / cam.depth_scale).astype(np.uint16)
    assert raised_blobs(depth, cam, mask, R, W) == []


def test_mask_off_the_chain_and_chain_off_the_mask():
    import cv2

    mask = np.zeros((120, 400), np.uint8)
    cv2.line(mask, (20, 60), (380, 60), 1, int(W))
    cv2.circle(mask, (200, 60 - 30), 30, 1, int(W))  # a loop the chain skips
    mask = mask.astype(bool)
    uv = np.column_stack([np.arange(20.0, 381.0), np.full(361, 60.0)])
    assert "lie off the traced chain" in unwalked_mask(uv, mask, W)
    straight = np.zeros_like(mask)
    straight[56:65, 20:381] = True
    assert unwalked_mask(uv, straight, W) == ""
    tags = np.full(len(uv), -1)
    assert off_mask_run(uv, tags, straight, W) == ""
    cut = straight.copy()
    cut[:, 150:170] = False  # the chain runs across 20 px of no rope
    assert "outside the rope mask" in off_mask_run(uv, tags, cut, W)
    tags[125:155] = -2  # ... unless that stretch is a bridged gap (an occluder)
    assert off_mask_run(uv, tags, cut, W) == ""


def _quality(**kw) -> FrameQuality:
    base = dict(status="ok", reason="", score=0.0, backend="classical", backend_score=1.0,
                mask_area_px=5000, mask_components=1, n_endpoints=2, n_junctions=1,
                n_crossings=1, crossings_resolved=1, traversed=True, chain_coverage=1.0,
                length_m=0.70, nominal_length_m=0.70, length_error=0.0, valid_depth_share=0.9,
                lifted_share=0.1)
    base.update(kw)
    return FrameQuality(**base)


@pytest.mark.parametrize("kw, verdict", [
    ({}, "ok"),
    ({"crossing_doubt": "a strand changes level"}, "fail"),
    ({"length_m": 0.72, "length_error": 0.0286}, "fail"),  # 2.9 % off with a crossing
    ({"length_m": 0.72, "length_error": 0.0286, "n_junctions": 0, "n_crossings": 0}, "ok"),
    ({"traversed": False, "chain_coverage": 0.95}, "fail"),  # not one chain at a junction
    ({"length_m": 0.77, "length_error": 0.1, "n_junctions": 0, "n_crossings": 0}, "fail"),
])
def test_doubtful_crossings_are_never_stored(kw, verdict):
    """A frame the crossing checks doubt fails: never ok, never warn (stored)."""
    q = assess(_quality(**kw), QualitySpec())
    assert q.status == verdict, q.reason


def test_the_checks_can_be_switched_off():
    q = assess(_quality(crossing_doubt="x", length_m=0.72, length_error=0.0286),
               QualitySpec(crossing_check=False))
    assert q.status == "ok"
