"""Perception: RGB-D frames of a rope on a table -> 70-point rope states (table frame, metres).

Public API (names resolve lazily: importing this package loads neither OpenCV, scikit-image nor
transformers; those load on first use, and a missing one raises MissingDependencyError)::

    CameraModel(fx, fy, cx, cy, width, height, depth_scale, T_table_from_camera=eye(4),
                distortion=(), depth_noise_k=0.0036, name="")
        .from_json(path) / .from_dict(d, file=None) / .to_json(path) / .to_dict()
        .preset("d435" | "d405", height_m=None, tilt_deg=0.0, width=640, height=480)
        .rays(uv) -> (M, 3) table-frame rays with camera z = 1;  .project(points) -> (uv, z)
    PerceptionProfile.load(name_or_path="default")       # perception/<name>.toml or a path
    perceive(color, depth, camera, profile="default", previous=None, *, file=None,
             episode=None, frame=None) -> PerceptionResult
    Perceiver(profile="default", camera=None).perceive(...)  # keeps a (SAM) backend loaded
    Tracker(perceiver, max_step_m=0.25, check=None).perceive(color, depth, camera, *, frame=,
            file=, moved_m=None)  # a recording's frames in order, the last accepted state as
        prior (end order, crossings, implausible jumps fail the frame); .counts, .state, .frame
    PerceptionResult(points (N, 3) float32, quality FrameQuality, mask, centreline_px, flipped)
    FrameQuality(status ok/warn/fail, reason, score, backend, backend_score, mask_area_px,
                 mask_components, n_endpoints, n_junctions, n_crossings, crossings_resolved,
                 traversed, chain_coverage, length_m, nominal_length_m, length_error,
                 valid_depth_share, lifted_share, seconds, n_ropes, flat_share, width_ratio,
                 prior_decided, jump_m, crossing_doubt, depth_crossings, raised_patches,
                 ends_at_junction)
    make_segmenter(profile) -> Segmenter (.segment(color, depth=None, camera=None) -> Segmentation)
    trace_centreline(mask, spec=None, deadline=None (s or a Deadline), working_size_px=None,
                     prior_uv=None,
                     box=None, pieces=None, height=None) -> Centreline  # 2D path; box/pieces:
        the segmenter's Segmentation.box/.pieces where known (spares scans of the mask);
        height: surface heights in rope radii (crossings.surface_radii), so that a crossing's
        pairing keeps each strand at its level
        (photos without depth); .n_ropes > 1: several ropes, never one chain; bounded: no
        deadline = the default budget (a failed Centreline past it), None = the default
        working size (segmenters downscale larger photos too)
    load_color(path) / load_depth(path) / check_frame(color, depth, camera, file=, frame=)
    render(state, camera, scene=None, grippers=(), seed=0) -> RenderedFrame  (ground truth)
    random_rope(rng, loop=None, lift=None) -> SyntheticRope
    evaluate(n=200, seed=0, profile="default", gripper_share=0.0) -> EvaluationReport
    (evaluation.py also has evaluate_robustness and evaluate_sequences: per frame vs tracked)
    fit_table_pose(depth, camera) -> CameraModel   # used when camera.json has no pose
    PerceptionError(DloDataError): names the file, episode and frame of a bad input.

Stages: segment.py (classical default) / sam.py (SAM 2, SAM 3 adapters) -> skeleton_graph.py +
centreline.py (mask pieces cut by an occluder are joined) -> lift3d.py -> resample.py ->
selfcheck.py (flat share, width) + crossings.py (depth against the trace's crossings) ->
quality.py, glued by pipeline.py; budget.py bounds the work
per frame (working size, time budget); tracking.py follows a recording (Tracker); `dlo_data.heap`
keeps frame buffers in the heap; numeric.py has norms and medians without NumPy's wrappers;
frames.py checks inputs, table.py fits a missing table pose, render.py + synthetic.py +
robustness.py + evaluation.py give ground truth. The state
convention: point 0 and point N-1 are the centres of the rope's end caps, neighbours equally
spaced along the rope; with `previous` the end order follows the previous frame, without it
the end with the smaller table x comes first.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__all__ = [
    "CameraModel", "Centreline", "FrameQuality", "Gripper", "PerceptionError",
    "PerceptionProfile", "PerceptionResult", "Perceiver", "RenderedFrame", "Scene", "SCENES",
    "Segmentation", "Segmenter", "SyntheticRope", "check_frame", "load_color", "load_depth",
    "evaluate", "fit_table_pose", "make_segmenter", "perceive", "point_errors", "random_rope",
    "render", "resample", "trace_centreline", "Tracker",
]

_LAZY = {
    "CameraModel": "camera", "Centreline": "centreline", "trace_centreline": "centreline",
    "FrameQuality": "quality", "PerceptionError": "errors", "PerceptionProfile": "profile",
    "PerceptionResult": "pipeline", "Perceiver": "pipeline", "perceive": "pipeline",
    "RenderedFrame": "render", "Scene": "render", "SCENES": "render", "Gripper": "render",
    "render": "render", "Segmentation": "segment", "Segmenter": "segment",
    "make_segmenter": "segmenters", "SyntheticRope": "synthetic", "random_rope": "synthetic",
    "check_frame": "frames", "load_color": "frames", "load_depth": "frames",
    "point_errors": "resample", "resample": "resample", "evaluate": "evaluation",
    "fit_table_pose": "table", "Tracker": "tracking",
}

if TYPE_CHECKING:  # pragma: no cover
    from dlo_data.perception.camera import CameraModel
    from dlo_data.perception.centreline import Centreline, trace_centreline
    from dlo_data.perception.errors import PerceptionError
    from dlo_data.perception.evaluation import evaluate
    from dlo_data.perception.frames import check_frame, load_color, load_depth
    from dlo_data.perception.pipeline import Perceiver, PerceptionResult, perceive
    from dlo_data.perception.profile import PerceptionProfile
    from dlo_data.perception.quality import FrameQuality
    from dlo_data.perception.render import SCENES, Gripper, RenderedFrame, Scene, render
    from dlo_data.perception.resample import point_errors, resample
    from dlo_data.perception.segment import Segmentation, Segmenter
    from dlo_data.perception.segmenters import make_segmenter
    from dlo_data.perception.synthetic import SyntheticRope, random_rope
    from dlo_data.perception.table import fit_table_pose
    from dlo_data.perception.tracking import Tracker


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f"dlo_data.perception.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dlo_data.perception' has no attribute {name!r}")
