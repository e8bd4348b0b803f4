"""Several ropes in one frame are reported as "N ropes" and never stored as one chain (issue 22,
point 6): two cables crossing each other (one mask, four free ends) and two cables side by side
(two pieces whose ends do not point at each other)."""

from __future__ import annotations

import numpy as np
import pytest

from dlo_data.perception import CameraModel, Perceiver, trace_centreline
from dlo_data.perception.render import render
from dlo_data.perception.resample import resample

pytest.importorskip("cv2")
pytest.importorskip("skimage")

CAM = CameraModel.preset("d435")


def _rope(xy: np.ndarray, length: float = 0.69) -> np.ndarray:
    """The first `length` metres of a dense polyline, as 70 points resting on the table."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[0.0], np.cumsum(seg)]) <= length
    pts = np.column_stack([xy[keep], np.full(keep.sum(), 0.005)])
    return resample(pts, 70)


def _two_ropes(a: np.ndarray, b: np.ndarray, seed: int = 0):
    """One frame with rope b lying over rope a (composited from two renders)."""
    fa, fb = render(a, CAM, seed=seed), render(b, CAM, seed=seed + 1)
    color = np.where(fb.mask[..., None], fb.color, fa.color)
    depth = np.where(fb.mask, fb.depth, fa.depth)
    return color, depth, fa.mask | fb.mask


t = np.linspace(-1, 1, 600)
ALONG_X = _rope(np.column_stack([0.36 * t, 0.03 * np.sin(4 * t)]))
V_SHAPE = _rope(np.column_stack([0.16 * t, 0.14 - 0.34 * t ** 2]))


@pytest.mark.parametrize("case", ["crossing", "side_by_side"])
def test_two_ropes_are_reported_not_stored(case: str):
    if case == "crossing":
        b = V_SHAPE
    else:
        a2 = ALONG_X.copy()
        a2[:, 1] += 0.04
        b = ALONG_X.copy()
        b[:, 1] -= 0.04
    a = ALONG_X if case == "crossing" else a2
    color, depth, mask = _two_ropes(a, b)
    res = Perceiver("default").perceive(color, depth, CAM)
    assert res.quality.status == "fail", res.quality.reason
    assert res.quality.n_ropes == 2 and "2 ropes" in res.quality.reason
    line = trace_centreline(mask)  # the 2D path (photos without depth) says so too
    assert not line.ok and line.n_ropes == 2 and "2 ropes" in line.reason


def test_one_rope_cut_by_an_occluder_is_still_one():
    f = render(ALONG_X, CAM, seed=3)
    mask = f.mask.copy()
    mask[:, 300:330] = False  # a bar across the rope: two pieces whose ends face each other
    line = trace_centreline(mask)
    assert line.ok and line.n_ropes == 1
