"""Frames + actions -> episodes: the part every camera layout (rgbd, HDF5, LeRobot, bag) shares.

A camera recording is T+1 rest frames and T actions; action k leads from frame k to frame k+1.
Frames stream through one at a time (only the 70 points of each are kept). A frame perception
rejects, a state that breaks the dataset's rules (`dlo_data.ingest.state_rules`), or an action
that is flagged, is reported with its file and frame and splits the episode there; problems that
make the whole recording untrustworthy (image sizes, depth unit, time going backwards, counts
that disagree) raise IngestError naming the file and frame.

Perception follows the recording (perception/tracking.py through `FramePerceiver.track()`): the
last accepted state is the prior of the next frame, and the recorded actions since bound how far
the rope can have moved; a frame that cannot follow is rejected as `track_jump`, its neighbours
are kept (the episode splits there).

End order: perception numbers the points from one end it picks (and keeps along the recording);
the rig's grasp indices count from the end the rig picked. When actions are commanded targets,
the first target that tells the ends apart decides: if it lies at the mirrored index, every
perceived state of the recording is reversed so that indices mean what the rig meant.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dlo_data.ingest import perceive_frames as pf
from dlo_data.ingest.action_hook import hook_step
from dlo_data.ingest.base import IngestContext, Recording
from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.rope_action import ActionLimits, RejectedAction, StepAction, resolve
from dlo_data.ingest.state_rules import state_message, state_problem
from dlo_data.records import EpisodeRecord
from dlo_data.schema import N_SEGMENTS

# A recording that has given no keepable state after this many frames (or seconds) is given up:
# a hostile file declaring 10^6 empty frames burnt 9.5 minutes of CPU before "nothing ingested".
MAX_BARREN_FRAMES = 2000
MAX_BARREN_S = 300.0


@dataclass
class Frame:
    """One rest frame as a reader produced it; `problem` marks a frame that could not be read."""

    index: int  # position in the recording's frame sequence (named in messages)
    file: str  # what to name in messages: an image path, or "file.hdf5:/dataset"
    color: np.ndarray | None = None  # (H, W, 3) uint8 RGB
    depth: np.ndarray | None = None  # (H, W) uint16 counts of camera.depth_scale
    state: np.ndarray | None = None  # (70, 3) when the recording already holds states
    timestamp: float | None = None
    problem: tuple[str, str] | None = None  # (reason, message), e.g. a corrupt image


def check_counts(n_frames: int, n_actions: int, *, file: str, actions_file: str) -> None:
    """T+1 frames need T actions; anything else means the two streams are not aligned."""
    if n_actions != n_frames - 1:
        raise IngestError(
            f"{n_frames} frames but {n_actions} actions in {actions_file}: expected "
            f"{max(n_frames - 1, 0)} (one action between consecutive frames)",
            file=file, reason="count_mismatch",
        )


@dataclass
class _Episode:
    frames: list[int] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    times: list[float | None] = field(default_factory=list)
    quality: list[float] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    active: list[np.ndarray] = field(default_factory=list)
    index: list[np.ndarray] = field(default_factory=list)
    delta: list[np.ndarray] = field(default_factory=list)


def episodes_from_frames(
    frames: Iterable[Frame],
    actions: Sequence[StepAction],
    *,
    camera: Any,
    recording: Recording,
    ctx: IngestContext,
    actions_file: str,
    rope: str | None = None,
    limits: ActionLimits | None = None,
    meta: dict[str, Any] | None = None,
) -> Iterator[EpisodeRecord]:
    """Yield the episodes of one recording as soon as each is closed (`limits`: the action
    bounds, by default the run's rope profile's)."""
    limits = limits or ctx.limits
    rules = ctx.rules
    ep = _Episode()
    local_id = 0
    last_time: float | None = None
    checked_scale = False
    track: pf.FrameTrack | None = None  # the recording's perception, prior = last accepted
    flip: bool | None = None  # reverse perceived states to the rig's end order; None: unknown
    last_raw: np.ndarray | None = None  # recorded state of the last frame (None if perceived)
    ep_recorded = False  # the recording's frames hold their own states (no perception)

    def close() -> Iterator[EpisodeRecord]:
        nonlocal ep, local_id
        if ep.active:
            # recorded states keep the recording's own point order (nothing was perceived)
            order = ("recording" if ep_recorded else
                     {None: "perception", False: "targets", True: "targets (reversed)"}[flip])
            yield _record(local_id, ep, recording, ctx, rope, {**(meta or {}), "end_order": order})
            local_id += 1
        elif ep.frames:  # a good frame between rejected ones: no transition, but counted
            ctx.reject("isolated_frame", "frame left without a neighbour to form a transition "
                       "(the frames around it were rejected)", file=str(recording.path),
                       frame=ep.frames[0])
        ep = _Episode()

    started, kept_any, barren = time.monotonic(), False, 0
    for fr in frames:
        ctx.frames_read += 1
        if not kept_any:
            barren += 1
            if barren > MAX_BARREN_FRAMES or time.monotonic() - started > MAX_BARREN_S:
                raise IngestError(
                    f"the first {barren - 1} frames ({time.monotonic() - started:.0f} s) gave no "
                    "state that could be kept (reasons above): recording given up rather than "
                    "read to its end", file=fr.file, frame=fr.index, reason="nothing_kept")
        if fr.timestamp is not None:
            if last_time is not None and not fr.timestamp > last_time:
                raise IngestError(
                    f"time stamps are not increasing: {fr.timestamp!r} s after {last_time!r} s",
                    file=fr.file, frame=fr.index, reason="timestamps",
                )
            last_time = fr.timestamp
        if fr.problem is not None:
            ctx.reject(fr.problem[0], fr.problem[1], file=fr.file, frame=fr.index)
            yield from close()
            continue
        raw: np.ndarray | None = None  # the recording's own state, before --units/--resample
        if fr.state is not None:
            raw = np.asarray(fr.state, dtype=np.float64)
            state = ctx.geometry.state(raw, file=fr.file, frame=fr.index)
            quality, status = 1.0, "ok"
        else:
            _check_images(fr, camera)
            if not checked_scale:
                pf.check_depth_scale(camera, fr.depth, file=fr.file, frame=fr.index)
                checked_scale = True
            if track is None:
                track = ctx.perceiver.track(limits.max_move)
            moved = _moved_since(actions, track.frame, fr.index, track.state, limits)
            seen = track.perceive(fr.color, fr.depth, camera, file=fr.file, frame=fr.index,
                                  moved_m=moved)
            if seen.status == "fail":
                if seen.jumped:
                    ctx.reject("track_jump", f"disagrees with the recording's track: "
                               f"{seen.reason}", file=fr.file, frame=fr.index)
                else:
                    ctx.reject("perception_fail", f"perception failed: {seen.reason}",
                               file=fr.file, frame=fr.index)
                yield from close()
                continue
            state, quality, status = seen.points, seen.quality, seen.status
            if status == "warn":
                ctx.warned[seen.reason or "unspecified"] += 1
            if state.shape != (N_SEGMENTS, 3):
                raise IngestError(
                    f"perception profile {ctx.perception!r} gives {state.shape[0]} points; "
                    f"the dataset schema needs {N_SEGMENTS}",
                    file=fr.file, frame=fr.index, reason="bad_profile",
                )
        if not np.all(np.isfinite(state)):
            ctx.reject("nan_state", "state has non-finite values", file=fr.file, frame=fr.index)
            yield from close()
            continue
        problem = state_problem(state, rules)
        if problem is not None:  # dropped like a flagged action: the rest of the recording stays
            ctx.reject(problem.rule, f"{state_message(problem, state, rules)}; state dropped, "
                       "episode split here", file=fr.file, frame=fr.index)
            yield from close()
            continue
        perceived = fr.state is None
        ep_recorded = not perceived
        if perceived and flip:
            state = state[::-1]
        if ep.frames and ep.frames[-1] == fr.index - 1:
            k = fr.index - 1
            try:
                step = actions[k]
                if step.raw is not None and ctx.action_hook is not None:
                    step = hook_step(ctx.action_hook, ctx.geometry.hook_fields(step.raw),
                                     ep.states[-1], step.timestamp)
                else:
                    step = ctx.geometry.step(step, last_raw)
                if perceived and flip is None:
                    flip = end_order_from_targets(step, ep.states[-1])
                    if flip:
                        ep.states = [s[::-1] for s in ep.states]
                        state = state[::-1]
                active, index, delta = resolve(step, ep.states[-1], limits)
            except RejectedAction as e:
                ctx.reject(e.reason, f"action {k}: {e.message}; episode split here",
                           file=actions_file, frame=k)
                yield from close()
            else:
                ep.active.append(active)
                ep.index.append(index)
                ep.delta.append(delta)
        else:
            yield from close()
        last_raw = raw
        kept_any = True
        ep.frames.append(fr.index)
        ep.states.append(state)
        ep.times.append(fr.timestamp)
        ep.quality.append(quality)
        ep.status.append(status)
    yield from close()


def _moved_since(actions: Sequence[StepAction], last: int | None, frame: int,
                 state: np.ndarray | None, limits: ActionLimits) -> float | None:
    """How far the recorded actions from frame `last` to `frame` move a hand in total (m), the
    bound on how far a rope at rest can have moved; None when an action does not say."""
    if last is None or not 0 <= last < frame <= len(actions):
        return None
    total = 0.0
    for k in range(last, frame):
        move = _action_move_m(actions[k], state, limits)
        if move is None:
            return None
        total += move
    return total


def _action_move_m(step: StepAction, state: np.ndarray | None, limits: ActionLimits
                   ) -> float | None:
    """The largest in-plane hand move of one recorded action (m), at most the largest move
    ingest accepts (so a unit mix-up only loosens the bound); 0 when no hand is active; None
    when the action does not say (a hook's raw row, a flagged action)."""
    if step.raw is not None or step.problem is not None:
        return None
    moves = [0.0]
    for cmd in (step.left, step.right):
        if not cmd.active:
            continue
        if cmd.delta is not None:
            moves.append(float(np.hypot(*cmd.delta[:2])))
        elif cmd.target is not None and state is not None and 0 <= cmd.index < len(state):
            t = np.asarray(cmd.target[:2], np.float64)
            n = len(state)
            moves.append(max(float(np.hypot(*(t - state[cmd.index, :2]))),
                             float(np.hypot(*(t - state[n - 1 - cmd.index, :2])))))
        else:
            return None
    return min(max(moves), limits.max_move)


def end_order_from_targets(step: StepAction, state: np.ndarray) -> bool | None:
    """True if the step's targets sit at mirrored indices of `state`, False if at the indices
    themselves, None if no target tells (idle hands, deltas, or a grasp near the middle)."""
    n = state.shape[0]
    for cmd in (step.left, step.right):
        if not (cmd.active and cmd.target is not None and 0 <= cmd.index < n):
            continue
        t = np.asarray(cmd.target[:2], dtype=np.float64)
        direct = float(np.hypot(*(t - state[cmd.index, :2])))
        mirrored = float(np.hypot(*(t - state[n - 1 - cmd.index, :2])))
        lo, hi = sorted((direct, mirrored))
        if hi > 2.0 * lo + 0.02:
            return mirrored < direct
    return None


def _check_images(fr: Frame, camera: Any) -> None:
    if fr.color is None:
        raise IngestError("frame has no colour image", file=fr.file, frame=fr.index,
                          reason="missing_color")
    if fr.depth is None:
        raise IngestError(
            "frame has no depth image: perception needs aligned depth (or give states)",
            file=fr.file, frame=fr.index, reason="missing_depth",
        )
    c, d = fr.color, fr.depth
    if c.ndim != 3 or c.shape[2] != 3:
        raise IngestError(f"colour image has shape {c.shape}, expected (H, W, 3)",
                          file=fr.file, frame=fr.index, reason="bad_image")
    if d.ndim == 3 and d.shape[2] == 1:
        d = fr.depth = d[:, :, 0]
    if d.shape != c.shape[:2]:
        raise IngestError(
            f"depth is {d.shape[1]}x{d.shape[0]} but colour is {c.shape[1]}x{c.shape[0]}: depth "
            "must be aligned to colour (same size)",
            file=fr.file, frame=fr.index, reason="depth_size",
        )
    if d.dtype != np.uint16:
        raise IngestError(f"depth has dtype {d.dtype}, expected uint16 counts",
                          file=fr.file, frame=fr.index, reason="bad_depth")
    h, w = pf.camera_size(camera)
    if c.shape[:2] != (h, w):
        raise IngestError(
            f"image is {c.shape[1]}x{c.shape[0]} but the camera model is {w}x{h}",
            file=fr.file, frame=fr.index, reason="camera_size",
        )


def _record(
    local_id: int, ep: _Episode, recording: Recording, ctx: IngestContext,
    rope: str | None, meta: dict[str, Any] | None,
) -> EpisodeRecord:
    times = None
    if all(t is not None for t in ep.times):
        times = np.asarray(ep.times, dtype=np.float64)
    return EpisodeRecord.from_actions(
        local_id,
        np.stack(ep.states),
        np.stack(ep.active),
        np.stack(ep.index),
        np.stack(ep.delta),
        source="real",
        rope_id=ctx.rope_id(rope),
        recipe_id=recording.recording_id,
        timestamps=times,
        quality={
            "perception_quality": np.asarray(ep.quality, dtype=np.float32),
            "perception_status": np.asarray(ep.status, dtype=str),
        },
        meta={"recording": recording.recording_id, "format": recording.format,
              "frames": [ep.frames[0], ep.frames[-1]], **(meta or {})},
    )
