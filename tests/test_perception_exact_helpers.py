"""The per-frame speed-ups of perception give the very floats and labels of what they replace.

Each helper below stands in for a NumPy or OpenCV call in the 640x480 hot path (issue 22, ingest
throughput); they are only worth having if they are bit-identical, so each is compared with the
call it replaces on random inputs, including the edge cases (ties, NaNs, odd shapes, borders).
"""

from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")


def test_row_norms_and_segment_lengths_equal_numpy():
    from dlo_data.perception.numeric import row_norms, segment_lengths

    rng = np.random.default_rng(0)
    for _ in range(400):
        n, k = int(rng.integers(0, 300)), int(rng.choice([1, 2, 3, 4]))
        dt = rng.choice([np.float32, np.float64])
        x = (rng.normal(size=(n, k)) * 10 ** rng.uniform(-4, 4)).astype(dt)
        if rng.random() < 0.3:
            x = x[::-1]
        a, b = np.linalg.norm(x, axis=1), row_norms(x)
        assert a.dtype == b.dtype and np.array_equal(a, b)
        a = np.linalg.norm(np.diff(x, axis=0), axis=1)
        assert np.array_equal(a, segment_lengths(x))
    ints = rng.integers(-50, 50, (40, 2))
    assert np.array_equal(np.linalg.norm(ints, axis=1), row_norms(ints))


def test_median_equals_numpy():
    from dlo_data.perception.numeric import median

    rng = np.random.default_rng(1)
    for _ in range(2000):
        n = int(rng.integers(1, 200))
        a = (rng.random(n) * 10 ** rng.uniform(-3, 3)).astype(rng.choice([np.float32, np.float64]))
        if rng.random() < 0.3:
            a = np.round(a)  # ties
        if rng.random() < 0.1:
            a[rng.integers(n)] = np.nan
        m1, m2 = np.median(a), median(a)
        assert type(m1) is type(m2)
        assert (np.isnan(m1) and np.isnan(m2)) or m1 == m2
    assert median(np.array([3, 1, 2], np.uint8)) == np.median(np.array([3, 1, 2], np.uint8))


def test_lab_distance_fast_path_equals_lookup_tables():
    from dlo_data.perception import segment

    rng = np.random.default_rng(2)
    lab = rng.integers(0, 256, (37, 53, 3)).astype(np.uint8)
    lab[0, :3] = [[0, 0, 0], [255, 255, 255], [0, 255, 0]]
    for ref in ([127, 137, 145], [0, 0, 0], [255, 255, 255], [3, 250, 128]):
        fast = segment._lab_distance(lab, np.float32(ref), np.ones(3, np.float32))
        # the generic path: one float32 table per channel, as before the fast path
        levels = np.arange(256, dtype=np.float32)[:, None]
        lut = np.square(levels - np.float32(ref)[None, :])[None]
        slow = cv2.sqrt(cv2.transform(cv2.LUT(lab, lut), np.ones((1, 3), np.float32)))
        assert fast.dtype == np.float32 and np.array_equal(fast, slow.reshape(fast.shape))
    # a half-integer reference or weights take the table path, still correct
    half = segment._lab_distance(lab, np.float32([127.5, 130, 140]), np.ones(3, np.float32))
    want = np.sqrt((np.square(lab.astype(np.float32) - np.float32([127.5, 130, 140]))).sum(-1))
    assert np.allclose(half, want, rtol=1e-6)


def test_image_channel_median_equals_numpy():
    from dlo_data.perception.segment import _channel_median, _image_channel_median

    rng = np.random.default_rng(8)
    for h, w in ((120, 160), (1, 1), (2, 3), (7, 5), (240, 320)):
        img = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
        img[: h // 2] = rng.integers(100, 104, (h // 2, w, 3))  # ties at the median
        want = np.median(img.reshape(-1, 3), axis=0)
        assert np.array_equal(_image_channel_median(img), want)
        assert np.array_equal(_channel_median(img.reshape(-1, 3)), want)


def test_every_fourth_equals_slicing():
    from dlo_data.perception.segment import _every_fourth

    rng = np.random.default_rng(3)
    for h, w in ((480, 640), (360, 640), (4, 4), (481, 640), (3, 7), (100, 1), (1280, 720)):
        img = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
        assert np.array_equal(_every_fourth(img), img[::4, ::4])


def test_components8_equal_opencv_labels():
    from dlo_data.perception.skeleton_graph import _components8, _components_of, _label8

    rng = np.random.default_rng(4)
    for _ in range(200):
        h, w = int(rng.integers(1, 40)), int(rng.integers(1, 40))
        mask = rng.random((h, w)) < rng.uniform(0.05, 0.6)
        stride = w + 2
        lab, n = _label8(mask)
        want = [[int(r) * stride + int(c) for r, c in zip(*np.nonzero(lab == k))]
                for k in range(1, n + 1)]
        r, c = np.nonzero(mask)
        assert _components8((r * stride + c).tolist(), stride) == want
        assert _components_of(mask, stride) == want


def test_components_of_many_pixels_takes_opencv_path(monkeypatch):
    from dlo_data.perception import skeleton_graph as sg

    rng = np.random.default_rng(5)
    mask = rng.random((60, 70)) < 0.3
    small = sg._components_of(mask, 72)
    monkeypatch.setattr(sg, "_FEW_PX", 0)
    assert sg._components_of(mask, 72) == small


def test_erosion_bound_never_skips_a_kernel_that_fits():
    """The colour filter skips cv2.erode where the chamfer distance shows no pixel can hold the
    kernel; it must never skip where the erosion would leave something."""
    from dlo_data.perception.segment import CHAMFER_BOUND, _chamfer, _outside_distance

    rng = np.random.default_rng(6)
    skipped = 0
    for _ in range(600):
        h, w = (int(v) for v in rng.integers(5, 60, 2))
        m = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(1, 5))):
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.circle(m, c, int(rng.integers(1, 15)), 1, -1)
            cv2.line(m, c, (int(rng.integers(0, w)), int(rng.integers(0, h))), 1,
                     int(rng.integers(1, 12)))
        if rng.random() < 0.5:
            m[rng.random(m.shape) < 0.05] ^= 1
        _, dt_max = _chamfer(m)
        for r in range(2, 12):
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
            if dt_max < CHAMFER_BOUND * _outside_distance(r):
                skipped += 1
                assert not cv2.countNonZero(cv2.erode(m, k)), (r, dt_max)
    assert skipped > 100  # the bound does skip (a bound that never fires would pass trivially)
    d = [_outside_distance(r) for r in range(2, 300)]
    assert all(b > a for a, b in zip(d, d[1:]))  # the thin-mask shortcut relies on this


def test_segmentation_box_and_pieces_match_the_mask():
    from dlo_data.perception import PerceptionProfile, make_segmenter
    from dlo_data.perception.camera import CameraModel
    from dlo_data.perception.render import SCENES, render
    from dlo_data.perception.synthetic import random_rope

    rng = np.random.default_rng(7)
    cam = CameraModel.preset("d435")
    seg = make_segmenter(PerceptionProfile.load("default"))
    for k in range(3):
        rope = random_rope(rng)
        fr = render(rope.state, cam, list(SCENES.values())[k % len(SCENES)], seed=k)
        s = seg.segment(fr.color, fr.depth, cam)
        assert s.box == cv2.boundingRect(s.mask.astype(np.uint8))
        n = cv2.connectedComponents(s.mask.astype(np.uint8), connectivity=8)[0] - 1
        assert s.pieces == n and s.area_px == int(s.mask.sum())
