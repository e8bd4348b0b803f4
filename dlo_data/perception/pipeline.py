"""perceive(): one RGB-D frame -> a 70-point rope state in the table frame, with its quality.

Segment (backend from the profile) -> ordered centreline (crossings resolved) -> 3D lift
(table plane where flat, depth where lifted) -> equal-arc-length resampling -> end order matched
to the previous frame -> self-checks (selfcheck.py) and the quality report. A `Perceiver` keeps
the backend loaded across frames. Work is bounded (budget.py): frames above the working size are
downscaled, and a frame past its time budget comes back failed with the stage it was in.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from dlo_data.perception.budget import BudgetExceeded, Deadline, working_scale
from dlo_data.perception.camera import CameraModel
from dlo_data.perception.centreline import Centreline, trace_centreline
from dlo_data.perception.crossings import (
    CrossingReport,
    box_heights,
    check_crossings,
    merged_crossings,
    off_mask_run,
    raised_blobs,
    surface_radii,
    unexplained_blobs,
    unwalked_mask,
)
from dlo_data.perception.frames import check_frame
from dlo_data.perception.lift3d import lift_chain
from dlo_data.perception.profile import PerceptionProfile
from dlo_data.perception.quality import FrameQuality, assess
from dlo_data.perception.resample import arc_length, orient, resample
from dlo_data.perception.segment import Segmentation, Segmenter
from dlo_data.perception.segmenters import make_segmenter
from dlo_data.perception.selfcheck import ChainChecks, check_chain


@dataclass
class PerceptionResult:
    points: np.ndarray  # (N, 3) float32, metres, table frame (z = 0 is the table)
    quality: FrameQuality
    mask: np.ndarray  # (H, W) bool rope mask
    centreline_px: np.ndarray  # (M, 2) ordered (u, v) pixels, in the order of `points`
    flipped: bool  # reversed to match `previous` (or the canonical end)
    crossing_report: CrossingReport | None = None  # what the depth said of the crossings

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
        _load_libraries()  # their import time must not count against the first frame's budget
        from dlo_data.heap import keep_freed_memory

        keep_freed_memory()  # image-sized buffers reused, not faulted in again every frame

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
        prof = self.profile
        deadline = Deadline(prof.budget.frame_s, t0)
        camera = camera or self.camera
        full_shape = color.shape[:2] if isinstance(color, np.ndarray) and color.ndim >= 2 else None
        color, depth, camera, scale = _to_working_size(color, depth, camera,
                                                       prof.budget.working_size_px)
        if camera is not None and not camera.pose_known and depth is not None \
                and getattr(depth, "shape", None) == color.shape[:2]:
            from dlo_data.perception.table import fit_table_pose

            camera = fit_table_pose(depth, camera, file=file, frame=frame)
        check_frame(color, depth, camera, file=file, episode=episode, frame=frame)
        assert depth is not None and camera is not None
        try:
            seg = self.segmenter.segment(color, depth, camera)
            deadline.check("segmentation")
            heights = box_heights(depth, camera, seg.mask, seg.box)
            # the frame is at its working size already (_to_working_size): no second scaling
            line = trace_centreline(seg.mask, prof.centreline, deadline, working_size_px=0,
                                    prior_uv=_prior_pixels(previous, camera), box=seg.box,
                                    pieces=seg.pieces,
                                    height=surface_radii(heights, seg.mask,
                                                         prof.rope.radius_m))
            result = self._finish(seg, line, depth, camera, previous, t0, heights)
        except BudgetExceeded as e:
            result = self._failed(str(e), color.shape[:2], t0)
        if scale < 1.0 and full_shape is not None:
            result = _to_full_size(result, full_shape)
        return result

    def _failed(self, reason: str, shape: tuple[int, int], t0: float) -> PerceptionResult:
        """A frame given up on (time budget): reported as fail with the reason, no state."""
        q = FrameQuality(
            status="fail", reason=reason, score=0.0, backend=self.segmenter.name,
            backend_score=0.0, mask_area_px=0, mask_components=0, n_endpoints=0, n_junctions=0,
            n_crossings=0, crossings_resolved=0, traversed=False, chain_coverage=0.0,
            length_m=0.0, nominal_length_m=self.profile.rope.length_m, length_error=1.0,
            valid_depth_share=0.0, lifted_share=0.0, seconds=time.perf_counter() - t0)
        n = self.profile.rope.n_points
        return PerceptionResult(np.full((n, 3), np.nan, np.float32), q, np.zeros(shape, bool),
                                np.zeros((0, 2)), False)

    def _finish(self, seg: Segmentation, line: Centreline, depth: np.ndarray,
                camera: CameraModel, previous: np.ndarray | None, t0: float,
                heights: tuple[np.ndarray, tuple[int, int, int, int]] | None = None
                ) -> PerceptionResult:
        prof, rope = self.profile, self.profile.rope
        n = rope.n_points
        if len(line.points) >= 2:
            lifted = lift_chain(line.points, depth, camera, rope, prof.lift,
                                line.node_of_point, line.width_px)
            pts3 = lifted.points
            valid_share = float(lifted.valid_depth.mean())
            lifted_share = float((lifted.lift_weight > 0.5).mean())
            checks = check_chain(line.points, line.node_of_point, lifted, seg.mask, camera,
                                 rope.radius_m, box=seg.box)
            crossing = check_crossings(line.points, lifted.surface_m, line.width_px,
                                       rope.radius_m, line.node_of_point, heights)
            blobs = raised_blobs(depth, camera, seg.mask, rope.radius_m, line.width_px, seg.box,
                                 heights)
            crossing.n_raised = len(blobs)
            merged = merged_crossings(crossing.n_crossings, line.n_junctions, len(blobs))
            if merged:
                crossing.problems.append(merged)
            crossing.problems += unexplained_blobs(blobs, line.points, crossing, line.width_px)
            for off in (unwalked_mask(line.points, seg.mask, line.width_px, seg.box),
                        off_mask_run(line.points, line.node_of_point, seg.mask, line.width_px)):
                if off:
                    crossing.problems.append(off)
        else:
            pts3 = np.zeros((1, 3))
            valid_share = lifted_share = 0.0
            checks = ChainChecks(0.0, 1.0)
            crossing = CrossingReport()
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
        q.flat_share, q.width_ratio = checks.flat_share, checks.width_ratio
        q.prior_decided = line.prior_decided
        q.crossing_doubt = "; ".join(dict.fromkeys(crossing.problems))
        q.depth_crossings = crossing.n_crossings
        q.raised_patches = crossing.n_raised
        q.ends_at_junction = line.ends_at_junction
        q.n_ropes = max(line.n_ropes, int(seg.info.get("whole_rope_pieces", 0)))
        if q.n_ropes == 1 and nominal > 0 and length >= 1.6 * nominal:
            q.n_ropes = int(round(length / nominal))  # pieces joined into one long "rope"
        q = assess(q, prof.quality)
        q.seconds = time.perf_counter() - t0
        return PerceptionResult(states.astype(np.float32), q, seg.mask, cl, flipped, crossing)


def _prior_pixels(previous: np.ndarray | None, camera: CameraModel) -> np.ndarray | None:
    """The previous frame's state in this (working-size) image's pixels, for the tracer."""
    if previous is None:
        return None
    prev = np.asarray(previous, np.float64)
    if prev.ndim != 2 or prev.shape[1] != 3 or len(prev) < 2 or not np.all(np.isfinite(prev)):
        return None
    uv, z = camera.project(prev)
    return uv if np.all(z > 0) else None


def _load_libraries() -> None:
    """Import what the classical stages use (seconds on a cold start, once per process)."""
    from dlo_data.perception._deps import load_classical

    load_classical()


def _to_working_size(color, depth, camera, max_side_px: int):
    """Colour, depth and camera downscaled together so the long side is <= max_side_px.

    Only a consistent frame is scaled (check_frame names what is wrong with any other)."""
    if not (isinstance(color, np.ndarray) and color.ndim == 3 and isinstance(depth, np.ndarray)
            and depth.shape == color.shape[:2] and camera is not None
            and (camera.width, camera.height) == (color.shape[1], color.shape[0])):
        return color, depth, camera, 1.0
    scale = working_scale(color.shape[0], color.shape[1], max_side_px)
    if scale >= 1.0:
        return color, depth, camera, 1.0
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    w, h = max(int(round(color.shape[1] * scale)), 1), max(int(round(color.shape[0] * scale)), 1)
    color = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)  # no mixed depths
    return color, depth, camera.resized(w, h), scale


def _to_full_size(result: PerceptionResult, shape: tuple[int, int]) -> PerceptionResult:
    """Mask and pixel path of a working-size result, back in the frame's own pixels."""
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    h, w = result.mask.shape
    mask = cv2.resize(result.mask.astype(np.uint8), (shape[1], shape[0]),
                      interpolation=cv2.INTER_NEAREST).astype(bool)
    cl = (result.centreline_px + 0.5) * np.array([shape[1] / w, shape[0] / h]) - 0.5
    return PerceptionResult(result.points, result.quality, mask, cl, result.flipped,
                            result.crossing_report)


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
    (N, 3) state of the same recording: it keeps the end order and settles crossings whose
    pairings bend alike (a whole recording: `tracking.Tracker`). file/episode/frame only label
    errors.
    Raises PerceptionError for a bad frame; a frame that is valid but unreadable as a rope comes
    back with `quality.status == "fail"` and the reason.
    """
    prof = profile if isinstance(profile, PerceptionProfile) else PerceptionProfile.load(profile)
    return _perceiver(prof).perceive(color, depth, camera, previous, file=file, episode=episode,
                                     frame=frame)
