"""The one door from ingest into `dlo_data.perception`: cameras, per-frame perception, rendering.

Every call ingest makes into perception goes through this module, so a change of the perception
API is a one-file fix here. It also holds the depth-unit sanity check: with the camera's pose the
table's depth is known, so a depth_scale off by 10x (D405 0.0001 vs D400 0.001) is caught on the
first frame instead of producing ropes 10x too far away.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.limits import read_text

DEPTH_SCALE_TOLERANCE = 0.25  # measured/expected table depth outside 1 +/- this: wrong unit


@dataclass(frozen=True)
class Perceived:
    """What ingest keeps of one frame's perception."""

    points: np.ndarray  # (70, 3) float64, table frame, metres
    quality: float  # [0, 1], stored as perception_quality
    status: str  # ok / warn / fail, stored as perception_status
    reason: str  # why warn/fail ("" when ok)
    jumped: bool = False  # failed by the tracking prior (disagrees with the track), not alone


# --- cameras -------------------------------------------------------------------------------
def load_camera(path: str | Path, *, require_pose: bool = True) -> Any:
    """CameraModel of a recording's camera.json (PerceptionError names the file if it is bad).

    Ingest requires the camera-to-table transform: without it the identity would put the table
    through the lens and every state would be wrong without any error.
    """
    import json

    from dlo_data.perception.camera import CameraModel

    text = read_text(path)  # a regular file of bounded size, before the camera module reads it
    camera = CameraModel.from_json(path)
    if require_pose:
        doc = json.loads(text)
        if "T_table_from_camera" not in doc:
            raise IngestError(
                "camera model lacks T_table_from_camera (4x4 camera-to-table transform, table "
                "z = 0 up); states are in the table frame, so it is required",
                file=str(path), reason="no_camera",
            )
    return camera


def camera_from_dict(d: dict[str, Any], *, file: str) -> Any:
    from dlo_data.perception.camera import CameraModel

    return CameraModel.from_dict(d, file=file)


def camera_to_dict(camera: Any) -> dict[str, Any]:
    return camera.to_dict()


def camera_size(camera: Any) -> tuple[int, int]:
    """(height, width) the camera's images must have."""
    return int(camera.height), int(camera.width)


def preset_camera(name: str = "d435", *, width: int = 640, height: int = 480,
                  tilt_deg: float = 0.0) -> Any:
    from dlo_data.perception.camera import CameraModel

    return CameraModel.preset(name, width=width, height=height, tilt_deg=tilt_deg)


def expected_table_depth(camera: Any, uv: np.ndarray) -> np.ndarray:
    """Camera-frame z (m) at which the rays through pixels uv (M, 2) meet the table z = 0."""
    rays = camera.rays(uv)  # table frame, camera-frame z = 1
    oz = float(camera.origin[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -oz / rays[:, 2]
    return np.where(t > 0, t, np.nan)


def check_depth_scale(camera: Any, depth: np.ndarray, *, file: str, frame: int) -> None:
    """Raise IngestError when the depth unit cannot be right for this camera pose.

    The rope covers a few percent of the image, so the median ratio of measured to expected
    table depth over a pixel grid is ~1 for the right unit and ~10 or ~0.1 for a wrong one.
    """
    h, w = depth.shape
    vv, uu = np.mgrid[h // 16 : h : h // 8, w // 16 : w : w // 8]
    uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64)
    counts = depth[vv.ravel(), uu.ravel()].astype(np.float64)
    expected = expected_table_depth(camera, uv)
    ok = (counts > 0) & np.isfinite(expected)
    if ok.sum() < 8:
        return  # too little valid depth or table out of view: nothing to compare against
    ratio = float(np.median(counts[ok] * camera.depth_scale / expected[ok]))
    if abs(ratio - 1.0) > DEPTH_SCALE_TOLERANCE:
        suggested = camera.depth_scale / ratio
        raise IngestError(
            f"depth_scale {camera.depth_scale:g} m per count looks wrong: the table measures "
            f"{ratio:.2f}x as far as the camera pose puts it (about {suggested:.2g} m per count "
            "would fit; RealSense D400 and ROS use 0.001, a D405 0.0001)",
            file=file, frame=frame, reason="bad_depth_scale",
        )


# --- perception ----------------------------------------------------------------------------
class FramePerceiver:
    """Perception with one profile: colour + depth + camera (+ previous state) -> 70 points.

    Holds one `dlo_data.perception.Perceiver`, so a heavy (SAM) backend loads once per worker.
    """

    def __init__(self, profile: str = "default") -> None:
        from dlo_data.perception import Perceiver

        self.profile_name = profile
        self._impl = Perceiver(profile)
        self.profile = self._impl.profile

    @property
    def n_points(self) -> int:
        return int(self.profile.rope.n_points)

    def perceive(
        self,
        color: np.ndarray,
        depth: np.ndarray,
        camera: Any,
        previous: np.ndarray | None = None,
        *,
        file: str = "",
        frame: int | None = None,
    ) -> Perceived:
        """One frame on its own (the per-frame path, for single images); a bad input raises
        PerceptionError naming file and frame. `previous` only orders the ends like it; a
        recording's frames go through `track()` instead, which also checks agreement."""
        result = self._impl.perceive(color, depth, camera, previous, file=file or None,
                                     frame=frame)
        q = result.quality
        points = np.asarray(result.points, dtype=np.float64)
        status, reason = str(q.status), str(q.reason or "")
        if status != "fail":
            broken = store_rule_problem(points)
            if broken:  # fails here, as one frame, not later as the whole recording
                status, reason = "fail", broken
        return Perceived(points=points, quality=float(q.score), status=status, reason=reason)

    def track(self, max_step_m: float | None = None) -> FrameTrack:
        """A tracker for one recording's frames, in order (perception/tracking.py).

        `max_step_m`: the largest move one action may make (default: the largest ingest
        accepts), used when the recorded actions do not say how far a hand moved."""
        from dlo_data.perception.tracking import Tracker

        if max_step_m is None:
            from dlo_data.ingest.rope_action import ActionLimits

            max_step_m = ActionLimits().max_move
        return FrameTrack(Tracker(self._impl, max_step_m=max_step_m, check=store_rule_problem))


class FrameTrack:
    """One recording's perception with the previous accepted state as the prior: end order,
    crossings and plausibility follow the track; a failed frame does not end it."""

    def __init__(self, tracker: Any) -> None:
        self._tracker = tracker

    @property
    def counts(self) -> dict[str, int]:
        """accepted / failed / jumped / reacquired / prior_decided frames so far."""
        return dict(self._tracker.counts)

    def perceive(self, color: np.ndarray, depth: np.ndarray, camera: Any, *, file: str = "",
                 frame: int | None = None, moved_m: float | None = None) -> Perceived:
        """The frame's state, numbered like the track's; `moved_m`: how far the recorded
        actions since the last accepted frame move a hand (None: unknown)."""
        before = self._tracker.counts["jumped"]
        result = self._tracker.perceive(color, depth, camera, frame=frame, file=file or None,
                                        moved_m=moved_m)
        q = result.quality
        return Perceived(points=np.asarray(result.points, dtype=np.float64),
                         quality=float(q.score), status=str(q.status),
                         reason=str(q.reason or ""),
                         jumped=self._tracker.counts["jumped"] > before)

    @property
    def frame(self) -> int | None:
        """Index of the last accepted frame (None before the first)."""
        return self._tracker.frame

    @property
    def state(self) -> np.ndarray | None:
        """The last accepted state, in the track's end order."""
        return self._tracker.state


def store_rule_problem(points: np.ndarray) -> str:
    """Why the store would refuse this one state ("" if it would not), checked per frame.

    The writer checks whole episodes: a single folded or off-table state used to make the
    whole recording "invalid_record" (issue 22, point 4). Checked here, only that frame goes.
    """
    from dlo_data.checks import check_physics
    from dlo_data.records import ActionRules

    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        return ""  # shape and NaN have their own, more specific messages downstream
    for problem in check_physics(points[None].astype(np.float32), ActionRules.permissive()):
        return f"state breaks the store's {problem.rule} rule: {problem.message}"
    return ""


# --- rendered frames of known states (scripts/make_samples.py, tests) ----------------------
def render_frame(state: np.ndarray, camera: Any, *, seed: int = 0, scene: str | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(colour (H, W, 3) uint8, depth (H, W) uint16) of a rope state: the perception renderer."""
    from dlo_data.perception.render import SCENES, render

    frame = render(np.asarray(state, dtype=np.float64), camera,
                   SCENES[scene] if scene else None, seed=seed)
    return frame.color, frame.depth
