"""Episode-level rules shared by the writer (refuse bad records) and `dlo-data validate`.

Each rule is a small function over one episode's arrays that yields `Problem`s naming the step,
so the writer and the validator report the same facts in the same words.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from dlo_data.records import ActionRules, EpisodeRecord
from dlo_data.schema import HANDS


@dataclass(frozen=True)
class Problem:
    rule: str
    message: str
    step: int | None = None


def check_shapes(rec: EpisodeRecord, n_segments: int) -> Iterator[Problem]:
    s = rec.states
    if s.ndim != 3 or s.shape[1:] != (n_segments, 3) or s.shape[0] < 2:
        yield Problem("shape", f"states must be (T+1, {n_segments}, 3) with T >= 1, got {s.shape}")
        return
    t = s.shape[0] - 1
    for name, arr, shape in (
        ("active", rec.active, (t, 2)),
        ("index", rec.index, (t, 2)),
        ("delta", rec.delta, (t, 2, 2)),
    ):
        if tuple(arr.shape) != shape:
            yield Problem("shape", f"{name} must be {shape} for {t} transitions, got {arr.shape}")
    if rec.timestamps is not None and np.shape(rec.timestamps) != (t + 1,):
        yield Problem("shape", f"timestamps must be ({t + 1},), got {np.shape(rec.timestamps)}")


def check_finite(states: np.ndarray, delta: np.ndarray) -> Iterator[Problem]:
    bad = ~np.isfinite(states).all(axis=(1, 2))
    for step in np.flatnonzero(bad)[:5]:
        yield Problem("finite", "state has non-finite values", int(step))
    bad_d = ~np.isfinite(delta).all(axis=(1, 2))
    for step in np.flatnonzero(bad_d)[:5]:
        yield Problem("finite", "action delta has non-finite values", int(step))


def check_actions(
    active: np.ndarray, index: np.ndarray, delta: np.ndarray, rules: ActionRules
) -> Iterator[Problem]:
    """Index range, idle hands clean, delta bounds, bimanual gap (paper Sec. III / IV-A)."""
    hands = HANDS
    mag = np.linalg.norm(delta.astype(np.float64), axis=-1)  # (T, 2)
    for h, name in enumerate(hands):
        act = active[:, h]
        idx = index[:, h].astype(np.int64)
        out = act & ((idx < 0) | (idx >= rules.n_segments))
        for step in np.flatnonzero(out)[:5]:
            yield Problem(
                "action_index",
                f"{name} grasp index {idx[step]} outside 0..{rules.n_segments - 1}",
                int(step),
            )
        idle_dirty = ~act & ((idx != 0) | (np.abs(delta[:, h]) > 0).any(axis=-1))
        for step in np.flatnonzero(idle_dirty)[:5]:
            yield Problem(
                "idle_hand",
                f"{name} hand is idle but carries index {idx[step]} / delta "
                f"{delta[step, h].tolist()} m (an idle hand must be index 0, delta (0, 0))",
                int(step),
            )
        lo, hi = rules.delta_min - rules.delta_slack, rules.delta_max + rules.delta_slack
        bad = act & ((mag[:, h] < lo) | (mag[:, h] > hi))
        for step in np.flatnonzero(bad)[:5]:
            yield Problem(
                "delta_bounds",
                f"{name} |delta| = {mag[step, h] * 1000:.3f} mm outside "
                f"[{rules.delta_min * 1000:g}, {rules.delta_max * 1000:g}] mm",
                int(step),
            )
    both = active[:, 0] & active[:, 1]
    gap = np.abs(index[:, 0].astype(np.int64) - index[:, 1].astype(np.int64))
    for step in np.flatnonzero(both & (gap < rules.min_bimanual_gap))[:5]:
        yield Problem(
            "bimanual_gap",
            f"bimanual grasps {index[step, 0]} and {index[step, 1]} are {gap[step]} segments "
            f"apart, need >= {rules.min_bimanual_gap}",
            int(step),
        )
    no_hand = ~active.any(axis=1)
    for step in np.flatnonzero(no_hand)[:5]:
        yield Problem("no_hand", "transition with neither hand active", int(step))


def check_physics(states: np.ndarray, rules: ActionRules) -> Iterator[Problem]:
    """Neighbour spacing near the segment length, nothing under the table or far away."""
    spacing = np.linalg.norm(np.diff(states.astype(np.float64), axis=1), axis=-1)  # (T+1, 69)
    rel = np.abs(spacing - rules.segment_length) / rules.segment_length
    worst = rel.max(axis=1)
    for step in np.flatnonzero(worst > rules.spacing_tolerance)[:5]:
        j = int(rel[step].argmax())
        yield Problem(
            "spacing",
            f"segments {j}-{j + 1} are {spacing[step, j] * 1000:.2f} mm apart, expected "
            f"{rules.segment_length * 1000:g} mm +/- {rules.spacing_tolerance * 100:g} %",
            int(step),
        )
    zmin = states[:, :, 2].min(axis=1)
    for step in np.flatnonzero(zmin < rules.table_z_min)[:5]:
        yield Problem(
            "below_table", f"a segment is at z = {zmin[step] * 1000:.2f} mm, under the table "
            f"(table_z_min = {rules.table_z_min * 1000:g} mm)",
            int(step),
        )
    far = np.abs(states).max(axis=(1, 2))
    for step in np.flatnonzero(far > rules.workspace_radius)[:5]:
        yield Problem(
            "workspace",
            f"a coordinate is {far[step]:.2f} m from the origin, outside the "
            f"{rules.workspace_radius:g} m workspace",
            int(step),
        )


def check_timestamps(timestamps: np.ndarray) -> Iterator[Problem]:
    d = np.diff(timestamps)
    for step in np.flatnonzero(~(d > 0))[:5]:
        yield Problem("timestamps", "time stamps are not strictly increasing", int(step) + 1)


def check_record(rec: EpisodeRecord, rules: ActionRules) -> list[Problem]:
    """Every rule the writer enforces before a single byte is written."""
    problems = list(check_shapes(rec, rules.n_segments))
    if problems:
        return problems
    problems += check_finite(rec.states, rec.delta)
    if problems:
        return problems
    problems += check_actions(rec.active, rec.index, rec.delta, rules)
    problems += check_physics(rec.states, rules)
    problems += check_timestamps(rec.timestamps_or_default())
    if rec.source not in ("sim", "real"):
        problems.append(Problem("source", f"source must be 'sim' or 'real', got {rec.source!r}"))
    return problems
