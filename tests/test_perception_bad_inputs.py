"""Bad frames: each gives a PerceptionError naming the file and frame and what is wrong."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dlo_data.errors import DloDataError
from dlo_data.perception import CameraModel, PerceptionError, check_frame, load_color, load_depth
from dlo_data.perception import perceive as perceive_frame
from dlo_data.perception.render import render
from dlo_data.perception.synthetic import random_rope

CAM = CameraModel.preset("d435")


@pytest.fixture(scope="module")
def frame():
    return render(random_rope(np.random.default_rng(2), loop=False, lift=False).state, CAM, seed=3)


def _where(e: pytest.ExceptionInfo, file: str, frame: int) -> str:
    msg = str(e.value)
    assert isinstance(e.value, DloDataError) and e.value.exit_code == 2
    assert file in msg and f"frame {frame}" in msg, msg
    return msg


def test_missing_depth(frame):
    with pytest.raises(PerceptionError) as e:
        perceive_frame(frame.color, None, CAM, file="ep0/color/000012.png", episode=0, frame=12)
    assert "no depth" in _where(e, "ep0/color/000012.png", 12)


def test_missing_depth_file(tmp_path):
    with pytest.raises(PerceptionError) as e:
        load_depth(tmp_path / "depth" / "000004.png", frame=4)
    assert "missing" in _where(e, "000004.png", 4)


def test_depth_of_another_size(frame):
    small = frame.depth[::2, ::2].copy()
    with pytest.raises(PerceptionError) as e:
        perceive_frame(frame.color, small, CAM, file="rec/depth/000007.png", frame=7)
    assert "320x240 but colour is 640x480" in _where(e, "rec/depth/000007.png", 7)


def test_wrong_depth_scale(frame):
    wrong = CameraModel.from_dict({**CAM.to_dict(), "depth_scale": 0.0001})  # D405 unit on D435
    with pytest.raises(PerceptionError) as e:
        perceive_frame(frame.color, frame.depth, wrong, file="rec/camera.json", frame=0)
    assert "depth_scale is probably wrong" in _where(e, "rec/camera.json", 0)


def test_missing_depth_scale(tmp_path):
    d = CAM.to_dict()
    del d["depth_scale"]
    with pytest.raises(PerceptionError, match="no depth_scale") as e:
        CameraModel.from_dict(d, file=str(tmp_path / "camera.json"))
    assert "camera.json" in str(e.value)


def test_depth_stored_as_8_bit_png(tmp_path, frame):
    p = tmp_path / "000003.png"
    Image.fromarray((frame.depth // 256).astype(np.uint8)).save(p)
    with pytest.raises(PerceptionError) as e:
        load_depth(p, episode=1, frame=3)
    assert "16-bit" in _where(e, "000003.png", 3)


def test_16_bit_depth_png_round_trips(tmp_path, frame):
    p = tmp_path / "000001.png"
    Image.fromarray(frame.depth).save(p)
    np.testing.assert_array_equal(load_depth(p), frame.depth)


@pytest.mark.parametrize("kind", ["color", "depth"])
def test_corrupt_image(tmp_path, frame, kind):
    p = tmp_path / "000009.png"
    Image.fromarray(frame.color).save(p)
    p.write_bytes(p.read_bytes()[: 200])  # truncated mid-stream
    loader = load_color if kind == "color" else load_depth
    with pytest.raises(PerceptionError) as e:
        loader(p, episode=2, frame=9)
    assert "corrupt" in _where(e, "000009.png", 9)


def test_not_an_image_at_all(tmp_path):
    p = tmp_path / "000010.jpg"
    p.write_text("hello")
    with pytest.raises(PerceptionError) as e:
        load_color(p, frame=10)
    assert "corrupt or not an image" in _where(e, "000010.jpg", 10)


def test_all_zero_depth_and_camera_size_mismatch(frame):
    with pytest.raises(PerceptionError, match="no valid pixel"):
        check_frame(frame.color, np.zeros_like(frame.depth), CAM, file="d.png", frame=1)
    other = CameraModel.preset("d435", width=1280, height=720)
    with pytest.raises(PerceptionError, match="camera model is for 1280x720"):
        check_frame(frame.color, frame.depth, other, file="d.png", frame=1)


def test_float_depth_is_refused(frame):
    with pytest.raises(PerceptionError, match="uint16"):
        check_frame(frame.color, frame.depth.astype(np.float32), CAM, file="d.npy", frame=5)
