"""Camera models and perception profiles: what a user writes in camera.json and *.toml."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dlo_data.errors import RecipeError
from dlo_data.perception import CameraModel, PerceptionError, PerceptionProfile
from dlo_data.resources import resource_dir


def test_camera_json_round_trip(tmp_path):
    cam = CameraModel.preset("d405", tilt_deg=15)
    cam.to_json(tmp_path / "camera.json")
    back = CameraModel.from_json(tmp_path / "camera.json")
    assert (back.fx, back.cy, back.width, back.depth_scale) == (cam.fx, cam.cy, 640, 0.0001)
    np.testing.assert_allclose(back.T_table_from_camera, cam.T_table_from_camera)


def test_camera_from_K_matrix_and_defaults():
    cam = CameraModel.from_dict({"K": [[600, 0, 320], [0, 601, 240], [0, 0, 1]], "width": 640,
                                 "height": 480, "depth_scale": 0.001})
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (600, 601, 320, 240)
    np.testing.assert_array_equal(cam.T_table_from_camera, np.eye(4))


@pytest.mark.parametrize("preset,scale", [("d435", 0.001), ("d405", 0.0001)])
def test_presets_look_down_at_the_table(preset, scale):
    cam = CameraModel.preset(preset)
    assert (cam.width, cam.height, cam.depth_scale) == (640, 480, scale)
    uv, z = cam.project(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]))
    np.testing.assert_allclose(uv[0], [cam.cx, cam.cy], atol=1e-6)
    assert z[0] == pytest.approx(cam.origin[2])
    # rays and projection agree: a point at depth z along the ray projects back to its pixel
    ray = cam.rays(uv[1:])[0]
    np.testing.assert_allclose(cam.origin + z[1] * ray, [0.1, 0.0, 0.0], atol=1e-9)


def test_distorted_camera_undistorts_rays():
    pytest.importorskip("cv2")
    plain = CameraModel.preset("d435")
    bent = CameraModel.from_dict({**plain.to_dict(), "distortion": [0.1, 0.0, 0.0, 0.0, 0.0]})
    corner = np.array([[600.0, 450.0]])
    assert not np.allclose(bent.rays(corner), plain.rays(corner))
    np.testing.assert_allclose(bent.rays(np.array([[plain.cx, plain.cy]])),
                               plain.rays(np.array([[plain.cx, plain.cy]])), atol=1e-9)


@pytest.mark.parametrize("patch,needle", [
    ({"depth_scale": None}, "no depth_scale"),
    ({"depth_scale": 1.0}, "depth_scale 1.0"),
    ({"depth_scale": -0.001}, "outside"),
    ({"fx": 0}, "focal lengths must be positive"),
    ({"T_table_from_camera": np.diag([2.0, 1, 1, 1]).tolist()}, "not orthonormal"),
])
def test_bad_camera_json_names_file_and_problem(tmp_path, patch, needle):
    d = {**CameraModel.preset("d435").to_dict(), **patch}
    if patch.get("depth_scale", 0) is None:
        del d["depth_scale"]
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(d))
    with pytest.raises(PerceptionError) as e:
        CameraModel.from_json(path)
    assert str(path) in str(e.value) and needle in str(e.value)


def test_corrupt_camera_json(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text("{not json")
    with pytest.raises(PerceptionError, match="not valid JSON"):
        CameraModel.from_json(path)


def test_shipped_profiles_load():
    names = sorted(p.stem for p in resource_dir("perception").glob("*.toml"))
    assert {"default", "trackdlo_blue", "mbest_pink", "sam2", "sam3"} <= set(names)
    for name in names:
        prof = PerceptionProfile.load(name)
        assert prof.rope.n_points == 70 and prof.name == name
    assert PerceptionProfile.load("default").segmentation.backend == "classical"
    assert PerceptionProfile.load("trackdlo_blue").segmentation.hsv_lower == (90, 90, 30)


def test_profile_typo_is_an_error_naming_the_key(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text("[segmentation]\nbackend = 'classical'\nmin_heigth_m = 0.0\n")
    with pytest.raises(RecipeError, match="min_heigth_m"):
        PerceptionProfile.load(p)


def test_unknown_backend_and_missing_profile(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text("[segmentation]\nbackend = 'yolo'\n")
    with pytest.raises(RecipeError, match="'yolo' unknown"):
        PerceptionProfile.load(p)
    with pytest.raises(RecipeError, match="shipped profiles: .*default"):
        PerceptionProfile.load("no_such_profile")


def test_camera_without_pose_gets_the_table_from_depth():
    """camera.json without T_table_from_camera: the table plane is fitted from the depth."""
    pytest.importorskip("cv2")
    from dlo_data.perception import Perceiver
    from dlo_data.perception.render import render
    from dlo_data.perception.synthetic import random_rope

    cam = CameraModel.preset("d435", tilt_deg=20)
    rope = random_rope(np.random.default_rng(4), loop=False, lift=False).state.astype(float)
    f = render(rope, cam, seed=2)
    no_pose = CameraModel.from_dict({k: v for k, v in cam.to_dict().items()
                                     if k != "T_table_from_camera"})
    assert not no_pose.pose_known and "T_table_from_camera" not in no_pose.to_dict()
    posed = no_pose.with_pose(cam.T_table_from_camera)
    assert posed.pose_known and posed.to_dict()["T_table_from_camera"] == cam.to_dict()[
        "T_table_from_camera"]
    res = Perceiver("default").perceive(f.color, f.depth, no_pose)
    got = res.points.astype(float)
    assert res.quality.status == "ok"
    assert np.abs(got[:, 2] - rope[:, 2]).max() < 0.004  # flat on the fitted table
    true = np.linalg.norm(rope[:, None] - rope[None], axis=2)
    err = min(np.abs(np.linalg.norm(g[:, None] - g[None], axis=2) - true).max()
              for g in (got, got[::-1]))
    assert err < 0.006  # same shape (either end first), in a table frame of its own


def test_exif_orientation_is_applied_on_load(tmp_path):
    """A phone photo stored sideways with EXIF orientation 6 loads upright (issue 22, point 8)."""
    from PIL import Image

    from dlo_data.perception import load_color

    upright = np.zeros((40, 60, 3), np.uint8)
    upright[:5, :, 0] = 255  # a red band along the top of the upright picture
    stored = np.rot90(upright, k=1).copy()  # the sensor's pixels: rotated 90 deg CCW, 60 x 40
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    path = tmp_path / "phone.jpg"
    Image.fromarray(stored).save(path, exif=exif.tobytes(), quality=95)
    img = load_color(path)
    assert img.shape == (40, 60, 3)
    assert img[:5, :, 0].mean() > 200 and img[-5:, :, 0].mean() < 50


def test_rope_color_is_read_and_checked(tmp_path):
    """`rope.color` steers segmentation: a bigger red stick of about the rope's length is taken
    for the rope when the colour is learnt, and left out when the profile names the blue rope."""
    import dataclasses

    import cv2

    from dlo_data.perception import Perceiver
    from dlo_data.perception.render import render
    from dlo_data.perception.resample import point_errors, resample

    cam = CameraModel.preset("d435")
    s = np.linspace(0, 0.69, 70)
    state = resample(np.column_stack([s - 0.345, 0.08 + 0.03 * np.sin(5 * s),
                                      np.full(70, 0.005)]), 70)
    f = render(state, cam, seed=1)
    img, depth = f.color.copy(), f.depth.copy()
    stick = np.zeros(depth.shape, np.uint8)
    cv2.line(stick, (40, 380), (600, 330), 1, 16)  # a red cable, thicker, ~0.75 m long
    img[stick > 0] = (200, 30, 25)
    depth[stick > 0] -= 8  # 8 mm above the table: depth alone does not tell it from the rope
    base = PerceptionProfile.load("default")
    learnt = Perceiver(base).perceive(img, depth, cam)
    blue = tuple(int(round(255 * c ** (1 / 2.2))) for c in (0.05, 0.12, 0.45))
    named = dataclasses.replace(base, rope=dataclasses.replace(base.rope, color=blue))
    told = Perceiver(named).perceive(img, depth, cam)
    assert point_errors(told.points.astype(float), state).max() < 0.01
    assert point_errors(learnt.points.astype(float), state).max() > 0.05
    bad = tmp_path / "bad.toml"
    bad.write_text('[rope]\ncolor = [300, 0, 0]\n')
    with pytest.raises(RecipeError, match="rope.color"):
        PerceptionProfile.load(bad)
