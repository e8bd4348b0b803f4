"""Pinhole camera model of an RGB-D camera with depth aligned to colour, placed over the table.

Holds what back-projection needs and nothing else: intrinsics, distortion, the depth unit
(`depth_scale`, metres per depth count; never assume 1/1000, see docs/findings.md, 'Depth
cameras') and the rigid transform from the camera frame (OpenCV: x right, y down, z forward) to
the table frame (z = 0 is the table surface, z up). It round-trips the `camera.json` of raw
recordings.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.perception.errors import PerceptionError

# Typical 640x480 intrinsics (approximate; a real recording must carry its own camera.json).
# depth_scale: D400 series 0.001 m per count, D405 0.0001 m (docs/findings.md, 'Depth cameras').
# depth_noise_k: RMS depth noise = k * z^2 (z in m), from ~0.9 mm at 0.5 m for a D435 and ~2.6 mm
# at 0.5 m for a D405.
PRESETS: dict[str, dict[str, Any]] = {
    "d435": dict(fx=615.0, fy=615.0, cx=319.5, cy=239.5, depth_scale=0.001, depth_noise_k=0.0036,
                 height_m=0.70),
    "d405": dict(fx=386.0, fy=386.0, cx=319.5, cy=239.5, depth_scale=0.0001, depth_noise_k=0.0104,
                 height_m=0.45),
}
_DEPTH_SCALE_RANGE = (1e-6, 0.01)  # metres per count: anything outside is a unit mistake


def look_at(eye: np.ndarray, target: np.ndarray, up_hint: np.ndarray | None = None) -> np.ndarray:
    """4x4 table_from_camera transform of a camera at `eye` looking at `target` (table frame)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    hint = np.array([0.0, 1.0, 0.0]) if up_hint is None else np.asarray(up_hint, dtype=np.float64)
    # Image "up" (-y of the camera) points along the hint's component orthogonal to the view.
    y = -(hint - z * float(hint @ z))
    if np.linalg.norm(y) < 1e-9:
        y = -np.array([1.0, 0.0, 0.0]) + z * z[0]
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, depth unit and pose of one camera; pixel (u, v) is centred at integer coords."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    depth_scale: float
    T_table_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    distortion: tuple[float, ...] = ()  # OpenCV plumb_bob (k1, k2, p1, p2[, k3]); () = none
    depth_noise_k: float = 0.0036  # renderer only: RMS depth noise = k z^2
    name: str = ""
    pose_known: bool = True  # False: camera.json had no T_table_from_camera (fit from depth)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_table_from_camera, dtype=np.float64)
        object.__setattr__(self, "T_table_from_camera", T)
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))
        self.validate()

    # --- checks -------------------------------------------------------------------------------
    def validate(self, file: str | None = None) -> None:
        """Raise PerceptionError naming `file` if a value cannot be a real camera."""
        def bad(msg: str) -> PerceptionError:
            return PerceptionError(msg, file=file or (self.name or None))

        for key in ("fx", "fy", "cx", "cy", "depth_scale"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad(f"camera {key} is {v!r}, expected a finite number")
        if self.fx <= 0 or self.fy <= 0:
            raise bad(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise bad(f"camera size must be positive, got {self.width}x{self.height}")
        lo, hi = _DEPTH_SCALE_RANGE
        if not lo <= self.depth_scale <= hi:
            raise bad(
                f"depth_scale {self.depth_scale!r} m per count is outside [{lo}, {hi}]; expected "
                "e.g. 0.001 (RealSense D400, ROS) or 0.0001 (D405)"
            )
        T = self.T_table_from_camera
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise bad(f"T_table_from_camera must be a finite 4x4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise bad("T_table_from_camera rotation is not orthonormal and right-handed")

    # --- geometry -----------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def origin(self) -> np.ndarray:
        """Camera centre in the table frame."""
        return self.T_table_from_camera[:3, 3].copy()

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Ray directions in the table frame for pixels (M, 2) (u, v); camera-frame z = 1 each.

        With z = 1 in the camera frame, `origin + depth * ray` is the point at measured depth.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if any(self.distortion):
            import cv2  # lazily: only distorted cameras need it

            pts = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, np.asarray(self.distortion))
            xy = pts.reshape(-1, 2)
        else:
            xy = np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy])
        d_cam = np.column_stack([xy, np.ones(len(xy))])
        return d_cam @ self.T_table_from_camera[:3, :3].T

    def project(self, points_table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coords (M, 2) and camera-frame depth (M,) of table-frame points (no distortion)."""
        T = np.linalg.inv(self.T_table_from_camera)
        p = np.asarray(points_table, dtype=np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
        z = p[:, 2]
        uv = np.column_stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy])
        return uv, z

    def metres_per_pixel(self, z: float | None = None) -> float:
        """Footprint of one pixel at depth z (default: the table below the camera centre)."""
        if z is None:
            z = float(abs(self.origin[2])) or 1.0
        return float(z) * 2.0 / (self.fx + self.fy)

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def preset(
        cls,
        name: str,
        *,
        height_m: float | None = None,
        tilt_deg: float = 0.0,
        width: int = 640,
        height: int = 480,
    ) -> CameraModel:
        """A RealSense preset ('d435', 'd405') at 640x480 looking down at the table origin.

        `tilt_deg` tilts the view away from vertical (camera moved towards -y, still aimed at the
        origin) the way a fixed overhead mount often is.
        """
        key = name.lower().replace("realsense", "").replace("_", "").replace("-", "").strip()
        if key not in PRESETS:
            raise PerceptionError(
                f"unknown camera preset {name!r}; expected one of {sorted(PRESETS)}")
        p = dict(PRESETS[key])
        h = float(height_m if height_m is not None else p.pop("height_m"))
        p.pop("height_m", None)
        sx, sy = width / 640.0, height / 480.0
        tilt = math.radians(tilt_deg)
        eye = np.array([0.0, -h * math.sin(tilt), h * math.cos(tilt)])
        T = look_at(eye, np.zeros(3), up_hint=np.array([0.0, 1.0, 0.0]))
        return cls(
            fx=p["fx"] * sx, fy=p["fy"] * sy, cx=(p["cx"] + 0.5) * sx - 0.5,
            cy=(p["cy"] + 0.5) * sy - 0.5, width=width, height=height,
            depth_scale=p["depth_scale"], depth_noise_k=p["depth_noise_k"], T_table_from_camera=T,
            name=f"{key}@{h:.2f}m" + (f"/tilt{tilt_deg:g}" if tilt_deg else ""),
        )

    def resized(self, width: int, height: int) -> CameraModel:
        """This camera for its images resized to width x height (perception's working size)."""
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                       cy=(self.cy + 0.5) * sy - 0.5, width=int(width), height=int(height))

    def with_pose(self, T_table_from_camera: np.ndarray) -> CameraModel:
        """This camera at a known pose (given, or fitted from depth): `pose_known` is then True."""
        return replace(self, T_table_from_camera=np.asarray(T_table_from_camera, dtype=np.float64),
                       pose_known=True)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "width": int(self.width), "height": int(self.height),
            "depth_scale": self.depth_scale, "distortion": list(self.distortion),
        }
        if self.pose_known:
            d["T_table_from_camera"] = self.T_table_from_camera.tolist()
        return d

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, file: str | None = None) -> CameraModel:
        """Build from a camera.json dict: fx/fy/cx/cy or K (3x3), width, height, depth_scale,
        optional distortion and T_table_from_camera (4x4; without it `pose_known` is False and
        perception fits the table plane from depth)."""
        def err(msg: str) -> PerceptionError:
            return PerceptionError(msg, file=file)

        d = dict(d)
        if "K" in d and "fx" not in d:
            K = np.asarray(d["K"], dtype=np.float64).reshape(3, 3)
            d.update(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
        if missing:
            raise err(f"camera model lacks {', '.join(missing)}")
        if "depth_scale" not in d or d["depth_scale"] is None:
            raise err(
                "camera model has no depth_scale (metres per depth count, e.g. 0.001 for a "
                "RealSense D435, 0.0001 for a D405); it is never assumed"
            )
        try:
            cam = cls(
                fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                width=int(d["width"]), height=int(d["height"]),
                depth_scale=float(d["depth_scale"]),
                T_table_from_camera=np.asarray(d.get("T_table_from_camera", np.eye(4)),
                                               dtype=np.float64),
                distortion=tuple(d.get("distortion") or ()), name=str(file or ""),
                pose_known=d.get("T_table_from_camera") is not None,
            )
        except PerceptionError as e:
            raise err(e.reason) from None
        except (TypeError, ValueError) as e:
            raise err(f"camera model has a malformed value: {e}") from None
        return cam

    @classmethod
    def from_json(cls, path: str | Path) -> CameraModel:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise PerceptionError("camera model file not found", file=str(path)) from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise PerceptionError(f"camera model is not valid JSON: {e}", file=str(path)) from None
        if not isinstance(d, dict):
            raise PerceptionError("camera model must be a JSON object", file=str(path))
        return cls.from_dict(d, file=str(path))
