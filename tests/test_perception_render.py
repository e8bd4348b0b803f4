"""The ground-truth renderer: geometry, depth units and noise, occlusion."""

from __future__ import annotations

import numpy as np
import pytest

from dlo_data.perception import CameraModel
from dlo_data.perception.render import SCENES, Gripper, Scene, render


def _straight(z: float = 0.005, n: int = 70) -> np.ndarray:
    x = (np.arange(n) - (n - 1) / 2) * 0.01
    return np.column_stack([x, np.zeros(n), np.full(n, z)])


@pytest.mark.parametrize("preset", ["d435", "d405"])
def test_depth_counts_use_the_camera_depth_scale(preset):
    cam = CameraModel.preset(preset)
    f = render(_straight(), cam, Scene(depth_noise=False), seed=0)
    assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
    assert f.depth.dtype == np.uint16
    table = f.depth[20, 20] * cam.depth_scale
    ray = cam.rays(np.array([[20.0, 20.0]]))[0]
    assert table == pytest.approx(-cam.origin[2] / ray[2], abs=cam.depth_scale)
    # the rope's top surface is one diameter above the table
    top = f.depth[int(round(cam.cy)), int(round(cam.cx))] * cam.depth_scale
    assert cam.origin[2] - top == pytest.approx(0.010, abs=2 * cam.depth_scale)


def test_rope_mask_width_matches_radius():
    cam = CameraModel.preset("d435")
    f = render(_straight(), cam, Scene(depth_noise=False), seed=0)
    width_px = f.mask[:, 320].sum()
    expected = 0.010 * cam.fx / (cam.origin[2] - 0.005)
    assert abs(width_px - expected) <= 1.5
    # end caps: the tube spans the polyline plus one radius at each end
    cols = np.flatnonzero(f.mask[int(round(cam.cy))])
    span_m = (cols.max() - cols.min() + 1) * (cam.origin[2] - 0.005) / cam.fx
    assert span_m == pytest.approx(0.70, abs=0.004)


def test_depth_noise_grows_with_distance_squared():
    stds = []
    for h in (0.4, 0.8):
        cam = CameraModel.preset("d435", height_m=h)
        f = render(np.array([[5.0, 5, 0.005], [5.01, 5, 0.005]]), cam, SCENES["blue_on_wood"],
                   seed=1)
        d = f.depth[100:380, 100:540].astype(float)
        d = d[d > 0] * cam.depth_scale
        stds.append(d.std())
    assert 2.5 < stds[1] / stds[0] < 6.0  # ~4x for twice the distance


def test_crossing_upper_strand_occludes_lower():
    cam = CameraModel.preset("d435")
    a = np.column_stack([np.linspace(-0.2, 0.2, 41), np.zeros(41), np.full(41, 0.005)])
    b = np.column_stack([np.zeros(41), np.linspace(-0.2, 0.2, 41), np.full(41, 0.015)])
    state = np.concatenate([a, b])  # not one rope, but two capsule chains crossing
    f = render(state, cam, Scene(depth_noise=False), seed=0)
    centre = f.depth[int(round(cam.cy)), int(round(cam.cx))] * cam.depth_scale
    assert cam.origin[2] - centre == pytest.approx(0.020, abs=0.0015)  # top of the upper strand


def test_gripper_occludes_the_rope():
    cam = CameraModel.preset("d435")
    plain = render(_straight(), cam, seed=0)
    held = render(_straight(), cam, grippers=(Gripper((0.0, 0.0, 0.005)),), seed=0)
    assert held.mask.sum() < plain.mask.sum() - 50
    assert held.color[240, 320].tolist() != plain.color[240, 320].tolist()
