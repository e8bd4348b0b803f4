"""perceive(): one RGB-D frame -> a 70-point rope state in the table frame, with its quality.

Segment (backend from the profile) -> ordered centreline (crossings resolved) -> 3D lift
(table plane where flat, depth where lifted) -> equal-arc-length resampling -> end order matched
to the previous frame -> quality report. A `Perceiver` keeps the backend loaded across frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from dlo_data.perception.camera import CameraModel
from dlo_data.perception.centreline import Centreline, trace_centreline
from dlo_data.perception.frames import check_frame
from dlo_data.perception.lift3d import lift_chain
from dlo_data.perception.profile import PerceptionProfile
from dlo_data.perception.quality import FrameQuality, assess
from dlo_data.perception.resample import arc_length, orient, resample
from dlo_data.perception.segment import Segmentation, Segmenter
from dlo_data.perception.segmenters import make_segmenter


@dataclass
class PerceptionResult:
    points: np.ndarray  # (N, 3) float32, metres, table frame (z = 0 is the table)
    quality: FrameQuality
    mask: np.ndarray  # (H, W) bool rope mask
    centreline_px: np.ndarray  # (M, 2) ordered (u, v) pixels, in the order of `points`
    flipped: bool  # reversed to match `previous` (or the canonical end)

    @property
    def ok(self) -> bool:
        return self.quality.status != "fail"


class Perceiver:
    """The perception stage for one profile; holds the (possibly heavy) segmenter."""

    def __init__(self, profile: PerceptionProfile | str = "default",
                 camera: CameraModel | None = None) -> None:
        self.profile = profile if isinstance(profile, PerceptionProfile) else \
            PerceptionProfile.load(profile)
        self.camera = camera
        self.segmenter: Segmenter = make_segmenter(self.profile)

    def perceive(
        self,
        color: np.ndarray,
        depth: np.ndarray | None,
        camera: CameraModel | None = None,
        previous: np.ndarray | None = None,
        *,
        file: str | None = None,
        episode: int | None = None,
        frame: int | None = None,
    ) -> PerceptionResult:
        """See `perceive`."""
        t0 = time.perf_counter()
        camera = camera or self.camera
        if camera is not None and not camera.pose_known and depth is not None \
                and getattr(depth, "shape", None) == color.shape[:2]:
            from dlo_data.perception.table import fit_table_pose

            camera = fit_table_pose(depth, camera, file=file, frame=frame)
        check_frame(color, depth, camera, file=file, episode=episode, frame=frame)
        assert depth is not None and camera is not None
        prof = self.profile
        seg = self.segmenter.segment(color, depth, camera)
        line = trace_centreline(seg.mask, prof.centreline)
        return self._finish(seg, line, depth, camera, previous, t0)

    def _finish(self, seg: Segmentation, line: Centreline, depth: np.ndarray,
                camera: CameraModel, previous: np.ndarray | None, t0: float) -> PerceptionResult:
        prof, rope = self.profile, self.profile.rope
        n = rope.n_points
        if len(line.points) >= 2:
            lifted = lift_chain(line.points, depth, camera, rope, prof.lift,
                                line.node_of_point, line.width_px)
            pts3 = lifted.points
            valid_share = float(lifted.valid_depth.mean())
            lifted_share = float((lifted.lift_weight > 0.5).mean())
        else:
            pts3 = np.zeros((1, 3))
            valid_share = lifted_share = 0.0
        states = resample(pts3, n)
        length = arc_length(pts3) + 2 * rope.radius_m if len(line.points) >= 2 else 0.0
        flipped = False
        if len(line.points) >= 2:
            states, flipped = orient(states, previous)
        cl = line.points[::-1] if flipped else line.points
        nominal = rope.length_m
        q = FrameQuality(
            status="ok", reason="", score=0.0, backend=seg.backend, backend_score=seg.score,
            mask_area_px=seg.area_px, mask_components=seg.n_components,
            n_endpoints=line.n_endpoints, n_junctions=line.n_junctions,
            n_crossings=line.n_crossings, crossings_resolved=line.crossings_resolved,
            traversed=line.ok, chain_coverage=line.coverage, length_m=float(length),
            nominal_length_m=nominal,
            length_error=float(abs(length / nominal - 1)) if nominal > 0 else 0.0,
            valid_depth_share=valid_share, lifted_share=lifted_share,
        )
        q = assess(q, prof.quality)
        q.seconds = time.perf_counter() - t0
        return PerceptionResult(states.astype(np.float32), q, seg.mask, cl, flipped)


@lru_cache(maxsize=4)
def _perceiver(profile: PerceptionProfile) -> Perceiver:
    return Perceiver(profile)


def perceive(
    color: np.ndarray,
    depth: np.ndarray | None,
    camera: CameraModel,
    profile: PerceptionProfile | str = "default",
    previous: np.ndarray | None = None,
    *,
    file: str | None = None,
    episode: int | None = None,
    frame: int | None = None,
) -> PerceptionResult:
    """One RGB-D frame -> rope state.

    color: (H, W, 3) uint8 RGB; depth: (H, W) uint16 counts of `camera.depth_scale`, aligned to
    colour; camera: intrinsics + depth_scale + T_table_from_camera; previous: the last frame's
    (N, 3) state of the same episode, to keep the end order. file/episode/frame only label errors.
    Raises PerceptionError for a bad frame; a frame that is valid but unreadable as a rope comes
    back with `quality.status == "fail"` and the reason.
    """
    prof = profile if isinstance(profile, PerceptionProfile) else PerceptionProfile.load(profile)
    return _perceiver(prof).perceive(color, depth, camera, previous, file=file, episode=episode,
                                     frame=frame)
