"""Every rule on every episode of one decoded shard at once, and the shard's statistics.

`validate` (and `verify`, through it) checks millions of rows. Calling the per-episode rules of
`dlo_data.checks` once per episode was most of validate's time beside the MCAP check (~2.7 s
per 2,000 episodes, Python overhead, not arithmetic). Here each rule's condition is evaluated
on all rows of a shard with numpy, with the same expressions as those rules; only an episode
where some condition holds goes through the per-episode rules, which write the messages. The
screen flags every episode the rules would fault (it is the same arithmetic, per row), so the
report is the one checking each episode by itself gives, in the same order.

`add_episodes` is `StatsAccumulator.add_arrays` for many episodes in one pass (bounded chunks
of rows); the release builder uses it too, so a release's recorded statistics and validate's
recomputation are the same arithmetic.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
import pyarrow as pa

from dlo_data.checks import check_actions, check_finite, check_physics, check_timestamps
from dlo_data.records import ActionRules
from dlo_data.store.integrity import Violation
from dlo_data.store.statistics import StatsAccumulator

CHUNK_ROWS = 2048  # rows per numpy pass: float64 temporaries of ~3 MB (cache-sized), ~20 %
# faster than 8192 rows here, and never of a whole shard

# episode id -> (the rules it is held to, a label for messages, e.g. "rules of input 'real'")
RulesOf = Mapping[int, tuple[ActionRules, str]]


def episode_runs(eid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of the runs of equal episode ids, in row order."""
    if len(eid) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, eid[1:] != eid[:-1]])
    return starts, np.r_[starts[1:], len(eid)]


def _per_run(flag: np.ndarray, starts: np.ndarray) -> np.ndarray:
    return np.logical_or.reduceat(flag, starts) if len(starts) else np.zeros(0, dtype=bool)


def _action_rows(act: np.ndarray, idx: np.ndarray, dl: np.ndarray, r: ActionRules
                 ) -> np.ndarray:
    """Rows whose action breaks a rule of `check_actions` (same expressions), per row."""
    idx64 = idx.astype(np.int64)
    mag = np.linalg.norm(dl.astype(np.float64), axis=-1)
    lo, hi = r.delta_min - r.delta_slack, r.delta_max + r.delta_slack
    bad = act & ((idx64 < 0) | (idx64 >= r.n_segments))
    bad |= ~act & ((idx64 != 0) | (np.abs(dl) > 0).any(axis=-1))
    bad |= act & ((mag < lo) | (mag > hi))
    row = bad.any(axis=1)
    both = act[:, 0] & act[:, 1]
    row |= both & (np.abs(idx64[:, 0] - idx64[:, 1]) < r.min_bimanual_gap)
    row |= ~act.any(axis=1)
    return row


SCREEN_MARGIN = 1e-4  # relative spacing: float32 rounding is < 2e-6 where it matters


def _physics_rows(states: np.ndarray, r: ActionRules) -> np.ndarray:
    """Rows whose state breaks a rule of `check_physics` (same expressions), per row.

    The spacing is first computed in float32 (half the memory traffic): a row whose every
    spacing is within the tolerance less `SCREEN_MARGIN` there is within it in float64 too
    (the float32 error of a spacing near the segment length is < 2e-6 of it), and every other
    row, NaN included, is decided by `check_physics`'s own float64 expression.
    """
    out = np.zeros(len(states), dtype=bool)
    seg, tol = r.segment_length, r.spacing_tolerance
    for c in range(0, len(states), CHUNK_ROWS):
        s = states[c : c + CHUNK_ROWS]
        d = np.diff(s, axis=1)
        near = np.abs(np.sqrt(np.einsum("ijk,ijk->ij", d, d)) - np.float32(seg)) / np.float32(seg)
        rows = np.flatnonzero(~(near.max(axis=1) <= tol - SCREEN_MARGIN))
        bad = np.zeros(len(s), dtype=bool)
        if len(rows):
            spacing = np.linalg.norm(np.diff(s[rows].astype(np.float64), axis=1), axis=-1)
            bad[rows] = (np.abs(spacing - seg) / seg).max(axis=1) > tol
        bad |= s[:, :, 2].min(axis=1) < r.table_z_min
        bad |= np.abs(s).max(axis=(1, 2)) > r.workspace_radius
        out[c : c + CHUNK_ROWS] = bad
    return out


def _finite_rows(states: np.ndarray, dl: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.zeros(len(states), dtype=bool)
    for c in range(0, len(states), CHUNK_ROWS):
        out[c : c + CHUNK_ROWS] = ~np.isfinite(states[c : c + CHUNK_ROWS]).all(axis=(1, 2))
    return out | (trans & ~np.isfinite(dl).all(axis=(1, 2)))


def suspect_episodes(states: np.ndarray, eid: np.ndarray, step: np.ndarray, ts: np.ndarray,
                     act: np.ndarray, idx: np.ndarray, dl: np.ndarray, valid: np.ndarray,
                     starts: np.ndarray, ends: np.ndarray, rules: list[ActionRules]
                     ) -> np.ndarray:
    """Per run: could any rule fault it? `rules[k]` is the rules run k is held to.

    True for every run the per-episode rules report a problem for (the conditions below are
    theirs, evaluated per row); a True run with no problem only costs its per-episode check.
    """
    rows = len(eid)
    lengths = ends - starts
    trans = np.ones(rows, dtype=bool)
    trans[ends - 1] = False  # the last row of an episode starts no transition
    sus = lengths < 2
    ids, counts = np.unique(eid[starts], return_counts=True)
    if (counts > 1).any():  # an episode's rows split within the shard
        sus |= np.isin(eid[starts], ids[counts > 1])
    expected = np.arange(rows) - np.repeat(starts, lengths)
    row = step != expected
    row |= valid != trans  # actions on every row but the last
    row |= _finite_rows(states, dl, trans)
    ts_bad = np.zeros(rows, dtype=bool)
    ts_bad[1:] = ~(np.diff(ts) > 0) & trans[:-1]
    row |= ts_bad
    group_of: dict[int, int] = {}  # id(rules) -> group number, in order of first use
    distinct: list[ActionRules] = []
    run_group = np.empty(len(starts), dtype=np.int64)
    for k, r in enumerate(rules):
        g = group_of.setdefault(id(r), len(distinct))
        if g == len(distinct):
            distinct.append(r)
        run_group[k] = g
    row_group = np.repeat(run_group, lengths)
    for g, r in enumerate(distinct):
        sel = slice(None) if len(distinct) == 1 else np.flatnonzero(row_group == g)
        bad = _action_rows(act[sel], idx[sel], dl[sel], r) & trans[sel]
        bad |= _physics_rows(states[sel], r)
        row[sel] |= bad
    return sus | _per_run(row, starts)


def check_rows(table: pa.Table, rel: str, rules: ActionRules,
               acc: StatsAccumulator | None = None, rules_of: RulesOf | None = None
               ) -> Iterator[Violation]:
    """Every rule on every episode of one shard; `rules_of` gives an episode its own rules (a
    release of several inputs: the rules of its input, else of its config), `rules` the rest.
    With `acc`, the statistics of every episode that has whole steps are added to it."""
    from dlo_data.store.arrow_table import actions_of, scalar_view, states_of

    try:
        states = states_of(table, rules.n_segments)
    except Exception as exc:
        yield Violation("state_shape", f"state column is not (70, 3) float32 per row ({exc})", rel)
        return
    eid = scalar_view(table.column("episode_id"))
    step = scalar_view(table.column("step"))
    ts = scalar_view(table.column("timestamp"))
    act, idx, dl = actions_of(table)
    valid = (scalar_view(table.column("has_action")).astype(bool)  # a release's rows have
             if "has_action" in table.column_names  # no nulls (dlo_data/release/rows.py)
             else np.asarray(table.column("left_active").is_valid()))
    starts, ends = episode_runs(eid)
    own = [rules_of.get(int(e), (rules, "")) if rules_of else (rules, "") for e in eid[starts]]
    sus = suspect_episodes(states, eid, step, ts, act, idx, dl, valid, starts, ends,
                           [r for r, _ in own])
    clean = ~sus
    if acc is not None and clean.any():
        add_episodes(acc, states, act, idx, dl, starts[clean], ends[clean])
    seen: set[int] = set()
    for k in np.flatnonzero(sus):  # every run of a repeated id is among them
        a, b = int(starts[k]), int(ends[k])
        e = int(eid[a])
        if e in seen:
            yield Violation("episode_continuity", "episode rows are split within the shard", rel, e)
        seen.add(e)
        if not np.array_equal(step[a:b], np.arange(b - a)):
            bad = int(np.flatnonzero(step[a:b] != np.arange(b - a))[0])
            yield Violation("step_contiguity", f"step {int(step[a + bad])} found where step "
                            f"{bad} was expected", rel, e, bad)
            continue
        if b - a < 2:
            yield Violation("episode_length", "episode has no transition", rel, e)
            continue
        if valid[b - 1] or not valid[a : b - 1].all():
            yield Violation("action_rows", "actions must be present on every row but the last",
                            rel, e)
        for p in check_finite(states[a:b], dl[a : b - 1]):
            yield Violation(p.rule, p.message, rel, e, p.step)
        r, label = own[k]
        suffix = f" ({label})" if label else ""
        for p in check_actions(act[a : b - 1], idx[a : b - 1], dl[a : b - 1], r):
            yield Violation(p.rule, p.message + suffix, rel, e, p.step)
        for p in check_physics(states[a:b], r):
            yield Violation(p.rule, p.message + suffix, rel, e, p.step)
        for p in check_timestamps(ts[a:b]):
            yield Violation(p.rule, p.message, rel, e, p.step)
        if acc is not None:
            acc.add_arrays(states[a:b], act[a : b - 1], idx[a : b - 1], dl[a : b - 1])


def add_episodes(acc: StatsAccumulator, states: np.ndarray, active: np.ndarray,
                 index: np.ndarray, delta: np.ndarray, starts: np.ndarray, ends: np.ndarray
                 ) -> None:
    """`acc.add_arrays` of every episode rows [starts[k], ends[k]) of these per-row arrays
    (active/index/delta hold an episode's last row too; it is left out as add_arrays expects),
    in one pass over bounded chunks of rows."""
    rows = len(states)
    if len(starts) == 0:
        return
    inc = np.zeros(rows + 1, dtype=np.int64)
    np.add.at(inc, starts, 1)
    np.add.at(inc, ends, -1)
    member = np.cumsum(inc[:-1]) > 0  # rows of the given episodes
    trans = member.copy()
    trans[ends - 1] = False  # rows that start a transition of the given episodes
    acc.episodes += len(starts)
    acc.transitions += int(trans.sum())
    fields = acc.fields
    for c in range(0, rows, CHUNK_ROWS):
        d = slice(c, c + CHUNK_ROWS)
        m, t = member[d], trans[d]
        acc.add_actions(np.asarray(active[d][t], dtype=bool), np.asarray(index[d][t]),
                        np.asarray(delta[d][t]))
        s = states[d]
        fields["state"].add(s if m.all() else s[m])
        stop = min(c + CHUNK_ROWS, rows - 1)  # row i's displacement needs row i + 1
        if stop > c:
            disp = states[c + 1 : stop + 1] - states[c:stop]
            keep = trans[c:stop]
            fields["displacement"].add(disp if keep.all() else disp[keep])


def stats_of_rows(states: np.ndarray, active: np.ndarray, index: np.ndarray,
                  delta: np.ndarray, eid: np.ndarray) -> StatsAccumulator:
    """The statistics of every episode of one shard's rows (a fresh accumulator)."""
    acc = StatsAccumulator()
    starts, ends = episode_runs(eid)
    if len(starts):
        add_episodes(acc, states, active, index, delta, starts, ends)
    return acc
