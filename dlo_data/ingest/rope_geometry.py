"""Recorded rope states and actions -> the schema's frame: metres, 70 points, table at z = 0.

Applied to what a recording itself states (tuple states, `/rope_state`, `observation.rope_state`,
targets and deltas), never to perceived states, which perception already gives as 70 points in
metres in the table frame. Order: units, then the height offset, then resampling. Resampling
places 70 points equally spaced by arc length along the polyline from the first recorded point to
the last, so the segment length becomes (polyline length) / 69; a grasp index into the recorded
points moves to the resampled point at the same arc length.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.rope_action import HandCommand, StepAction
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.schema import N_SEGMENTS

HOOK_POSITIONS = ("s_obs", "s_next", "tgtA", "tgtB", "target")  # (..., 3) points: scale + z
HOOK_LENGTHS = ("delta", "left_delta", "right_delta")  # lengths: scale only


def arc_positions(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (N,) along a polyline (N, 3)."""
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]


def resample_arc(points: np.ndarray, n: int = N_SEGMENTS) -> np.ndarray:
    """n points equally spaced by arc length from points[0] to points[-1]."""
    s = arc_positions(points)
    if not s[-1] > 0:
        raise ValueError("all points coincide: no rope to resample")
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, d]) for d in range(3)], axis=1)


def mm_hint(values: np.ndarray) -> str:
    """A hint when lengths stated as metres are plainly millimetres (a rope hundreds of metres
    long, or neighbours more than half a metre apart)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)] if v.ndim == 1 else v
    if v.size == 0:
        return ""
    big = float(np.nanmax(np.abs(v))) > 20.0
    spaced = v.ndim == 2 and v.shape[0] > 1 and float(np.nanmedian(
        np.linalg.norm(np.diff(v, axis=0), axis=1))) > 0.5
    return " (the values look like millimetres: pass --units mm)" if big or spaced else ""


def real_array(raw: object, what: str, *, file: str, frame: int | None = None) -> np.ndarray:
    """float64 of an array of real numbers; IngestError(bad_dtype) for complex, strings or
    objects (a complex128 state used to lose its imaginary part with only a numpy warning)."""
    a = np.asarray(raw)
    if a.dtype.kind not in "iuf":
        raise IngestError(f"{what} has dtype {a.dtype}: real numbers are needed",
                          file=file, frame=frame, reason="bad_dtype")
    return a.astype(np.float64, copy=False)


class RopeGeometry:
    """The mapping of one profile; `state` and `step` are pure functions of their inputs."""

    def __init__(self, profile: RopeProfile) -> None:
        self.profile = profile

    def state(self, raw: np.ndarray, *, file: str, frame: int | None = None) -> np.ndarray:
        """(70, 3) metres of a recorded (N, 3) state; IngestError(bad_shape) if it cannot be."""
        a = real_array(raw, "state", file=file, frame=frame)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 2:
            raise IngestError(f"state has shape {a.shape}, expected (N, 3) points",
                              file=file, frame=frame, reason="bad_shape")
        if a.shape[0] != N_SEGMENTS and not self.profile.resample:
            raise IngestError(
                f"state has {a.shape[0]} points, the schema has {N_SEGMENTS}: pass --resample to "
                f"resample them to {N_SEGMENTS} by arc length", file=file, frame=frame,
                reason="bad_shape")
        a = a * self.profile.scale
        a[:, 2] += self.profile.z_offset
        if a.shape[0] != N_SEGMENTS and np.all(np.isfinite(a)):
            try:
                a = resample_arc(a)
            except ValueError as e:
                raise IngestError(str(e), file=file, frame=frame, reason="bad_shape") from None
        return a

    def step(self, step: StepAction, raw_state: np.ndarray | None = None) -> StepAction:
        """The action in metres and in indices of the 70 stored points.

        `raw_state` is the recorded state the action leaves (needed to move indices when the
        state is resampled); None when the state is already 70 points (e.g. perceived).
        """
        p = self.profile
        n_raw = N_SEGMENTS if raw_state is None else int(np.shape(raw_state)[0])
        if p.scale == 1.0 and p.z_offset == 0.0 and n_raw == N_SEGMENTS:
            return step
        arc = None
        if n_raw != N_SEGMENTS:
            arc = arc_positions(np.asarray(raw_state, dtype=np.float64))
        hands = []
        problem = step.problem
        for name, cmd in (("left", step.left), ("right", step.right)):
            if not cmd.active:
                hands.append(cmd)
                continue
            index = cmd.index
            if arc is not None:
                if not 0 <= index < n_raw:
                    problem = problem or ("bad_index", f"{name} grasp index {index} outside "
                                          f"0..{n_raw - 1} of the recorded {n_raw} points")
                    hands.append(cmd)
                    continue
                index = int(round(arc[index] / arc[-1] * (N_SEGMENTS - 1))) if arc[-1] > 0 else 0
            delta = None if cmd.delta is None else (cmd.delta[0] * p.scale, cmd.delta[1] * p.scale)
            target = None if cmd.target is None else (
                cmd.target[0] * p.scale, cmd.target[1] * p.scale, cmd.target[2] * p.scale
                + p.z_offset)
            hands.append(HandCommand(True, index, delta, target, cmd.executed))
        return replace(step, left=hands[0], right=hands[1], problem=problem)

    def hook_fields(self, fields: Mapping[str, Any]) -> dict[str, Any]:
        """A recording's fields as an --action-hook sees them: in metres, like its state.

        With --units mm the hook used to get the recording's fields in mm beside a state in
        metres. Points the layouts know (`s_obs`/`s_next`, targets, the states array and its
        `<states>_next`) get the units and the z offset; deltas and the profile's
        `hook_lengths` the units only; any other field (forces, quaternions, flags, `time` in
        s) is passed as recorded. Converted values are float64 arrays (NaN stays NaN)."""
        p = self.profile
        if p.scale == 1.0 and p.z_offset == 0.0:
            return dict(fields)
        points = (*HOOK_POSITIONS, p.states_key, f"{p.states_key}_next")
        lengths = (*HOOK_LENGTHS, *p.hook_lengths)
        out = dict(fields)
        for name, value in fields.items():
            if value is None or isinstance(value, (str, bool)) or (
                    name not in points and name not in lengths):
                continue
            try:
                a = np.asarray(value, dtype=np.float64) * p.scale
            except (TypeError, ValueError):
                continue  # not numbers: the hook sees it as recorded and decides
            if name in points and a.ndim >= 1 and a.shape[-1] == 3:
                a[..., 2] += p.z_offset
            out[name] = a
        return out
