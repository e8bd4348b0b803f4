"""Reading and checking RGB-D frames before perception sees them.

Every problem is a PerceptionError naming the file and frame: missing depth, a depth image of
another size than its colour image, a depth image that is not 16-bit counts, a corrupt or
unreadable image, a camera model that does not fit the frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dlo_data.perception.camera import CameraModel
from dlo_data.perception.errors import PerceptionError


def load_color(path: str | Path, *, episode: int | None = None, frame: int | None = None
               ) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a PNG/JPEG; corrupt files raise PerceptionError naming them.

    The EXIF orientation is applied (a phone stores pixels sideways and says so in EXIF; labels
    drawn on the upright photo would otherwise disagree with the pixels)."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()
            arr = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    except FileNotFoundError:
        raise PerceptionError("colour image not found", file=str(path), episode=episode,
                              frame=frame) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise PerceptionError(f"colour image is corrupt or not an image ({e})", file=str(path),
                              episode=episode, frame=frame) from None
    return arr


def load_depth(path: str | Path, *, episode: int | None = None, frame: int | None = None
               ) -> np.ndarray:
    """(H, W) uint16 depth counts from a 16-bit PNG (or .npy); the unit is the camera's."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    where = dict(file=str(path), episode=episode, frame=frame)
    if not path.exists():
        raise PerceptionError("depth image is missing (depth is needed for 3D states)", **where)
    try:
        if path.suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        else:
            with Image.open(path) as im:
                im.load()
                if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                    raise PerceptionError(
                        f"depth image has mode {im.mode!r}; expected 16-bit single-channel depth "
                        "counts", **where)
                arr = np.asarray(im)
    except PerceptionError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise PerceptionError(f"depth image is corrupt or not an image ({e})", **where) from None
    if arr.ndim != 2:
        raise PerceptionError(f"depth image has shape {arr.shape}; expected (H, W)", **where)
    if arr.dtype != np.uint16:
        if np.issubdtype(arr.dtype, np.integer) and arr.min() >= 0 and arr.max() <= 65535:
            arr = arr.astype(np.uint16)
        else:
            raise PerceptionError(f"depth image has dtype {arr.dtype}; expected uint16 counts",
                                  **where)
    return arr


def check_frame(
    color: np.ndarray,
    depth: np.ndarray | None,
    camera: CameraModel | None,
    *,
    file: str | None = None,
    episode: int | None = None,
    frame: int | None = None,
) -> None:
    """Raise PerceptionError unless colour, depth and camera describe one valid frame."""
    where = dict(file=file, episode=episode, frame=frame)
    if not isinstance(color, np.ndarray) or color.ndim != 3 or color.shape[2] != 3:
        shape = getattr(color, "shape", None)
        raise PerceptionError(f"colour image has shape {shape}; expected (H, W, 3)", **where)
    if color.dtype != np.uint8:
        raise PerceptionError(f"colour image has dtype {color.dtype}; expected uint8", **where)
    if depth is None:
        raise PerceptionError("frame has no depth image (depth is needed for 3D states)", **where)
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise PerceptionError(
            f"depth image has shape {getattr(depth, 'shape', None)}; expected (H, W)", **where)
    if depth.shape != color.shape[:2]:
        raise PerceptionError(
            f"depth image is {depth.shape[1]}x{depth.shape[0]} but colour is "
            f"{color.shape[1]}x{color.shape[0]}; depth must be aligned to colour", **where)
    if depth.dtype != np.uint16:
        raise PerceptionError(f"depth image has dtype {depth.dtype}; expected uint16 counts",
                              **where)
    if camera is None:
        raise PerceptionError("no camera model (intrinsics, depth_scale, pose) for this frame",
                              **where)
    if (camera.width, camera.height) != (color.shape[1], color.shape[0]):
        raise PerceptionError(
            f"camera model is for {camera.width}x{camera.height} but the frame is "
            f"{color.shape[1]}x{color.shape[0]}", **where)
    if not _any_nonzero(depth):
        raise PerceptionError("depth image has no valid pixel (all zero)", **where)
    # a depth_scale off by 10x puts the table far from where the pose says it is
    table_z = _median_table_depth(depth, camera)
    expected = _expected_table_depth(camera)
    if expected is not None and table_z > 0 and not 0.5 < table_z / expected < 2.0:
        raise PerceptionError(
            f"depth_scale {camera.depth_scale} puts the table at {table_z:.3f} m but the camera "
            f"pose puts it at {expected:.3f} m; the depth_scale is probably wrong "
            "(D400: 0.001, D405: 0.0001 m per count)", **where)


def _any_nonzero(depth: np.ndarray) -> bool:
    """depth.any() by cv2.countNonZero where OpenCV is loaded (one SIMD pass, no bool array)."""
    import sys

    cv2 = sys.modules.get("cv2")
    if cv2 is None or depth.dtype != np.uint16 or not depth.flags.c_contiguous:
        return bool(depth.any())
    return cv2.countNonZero(depth) > 0


def _median_table_depth(depth: np.ndarray, camera: CameraModel) -> float:
    sub = depth[::8, ::8]
    sub = sub[sub > 0]
    return float(np.median(sub)) * camera.depth_scale if len(sub) else 0.0


def _expected_table_depth(camera: CameraModel) -> float | None:
    """Camera z at which the image centre's ray meets the table plane (None if it never does)."""
    ray = camera.rays(np.array([[camera.cx, camera.cy]]))[0]
    if ray[2] >= -1e-9:
        return None
    return float(-camera.origin[2] / ray[2])
