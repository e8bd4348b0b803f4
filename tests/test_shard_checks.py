"""The whole-shard rule screen (`dlo_data.shard_checks`) reports exactly what checking every
episode one by one reports, and its statistics equal the per-episode accumulation.

The reference below is the per-episode loop `validate` ran before the screen existed, kept
literally; every damage the rules know is applied (alone and in random combinations) to real
Arrow tables of the store's codec, and the two reports must be the same lists.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pyarrow as pa
import pytest

from dlo_data.checks import check_actions, check_finite, check_physics, check_timestamps
from dlo_data.records import ActionRules
from dlo_data.shard_checks import add_episodes, check_rows, episode_runs
from dlo_data.store.arrow_table import actions_of, records_to_table, scalar_view, states_of
from dlo_data.store.integrity import Violation
from dlo_data.store.statistics import Moments, StatsAccumulator
from dlo_data.synthetic import random_episode
from dlo_data.validate import _diff


def reference(table: pa.Table, rel: str, rules: ActionRules, acc: StatsAccumulator,
              rules_of: dict[int, tuple[ActionRules, str]]) -> Iterator[Violation]:
    """validate's per-episode loop before the screen (labels added as check_rows adds them)."""
    states = states_of(table, rules.n_segments)
    eid = scalar_view(table.column("episode_id"))
    step = scalar_view(table.column("step"))
    ts = scalar_view(table.column("timestamp"))
    act, idx, dl = actions_of(table)
    valid = np.asarray(table.column("left_active").is_valid())
    starts = np.flatnonzero(np.r_[True, eid[1:] != eid[:-1]])
    ends = np.r_[starts[1:], len(eid)]
    seen: set[int] = set()
    for a, b in zip(starts, ends):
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
        own, label = rules_of.get(e, (rules, ""))
        sfx = f" ({label})" if label else ""
        for p in check_actions(act[a : b - 1], idx[a : b - 1], dl[a : b - 1], own):
            yield Violation(p.rule, p.message + sfx, rel, e, p.step)
        for p in check_physics(states[a:b], own):
            yield Violation(p.rule, p.message + sfx, rel, e, p.step)
        for p in check_timestamps(ts[a:b]):
            yield Violation(p.rule, p.message, rel, e, p.step)
        acc.add_arrays(states[a:b], act[a : b - 1], idx[a : b - 1], dl[a : b - 1])


N_EP, T = 24, 9


def _cols(table: pa.Table) -> dict[str, np.ndarray]:
    out = {}
    for name in ("episode_id", "step", "timestamp"):
        out[name] = scalar_view(table.column(name)).copy()
    out["state"] = states_of(table).copy()
    act, idx, dl = actions_of(table)
    out["active"], out["index"], out["delta"] = act.copy(), idx.copy(), dl.copy()
    out["valid"] = np.asarray(table.column("left_active").is_valid()).copy()
    return out


def _table(base: pa.Table, c: dict[str, np.ndarray], order: np.ndarray | None = None
           ) -> pa.Table:
    """`base` with the mutated columns written back (rows reordered/dropped by `order`)."""
    rows = np.arange(base.num_rows) if order is None else order
    t = base.take(pa.array(rows))
    arrays = {n: t.column(n) for n in t.column_names}
    arrays["episode_id"] = pa.array(c["episode_id"][rows], pa.int64())
    arrays["step"] = pa.array(c["step"][rows], pa.int32())
    arrays["timestamp"] = pa.array(c["timestamp"][rows], pa.float64())
    arrays["state"] = pa.FixedSizeListArray.from_arrays(
        pa.array(c["state"][rows].reshape(-1)), 210)
    mask = ~c["valid"][rows]
    for h, hand in enumerate(("left", "right")):
        arrays[f"{hand}_active"] = pa.array(c["active"][rows, h], mask=mask)
        arrays[f"{hand}_index"] = pa.array(c["index"][rows, h].astype(np.int16), mask=mask)
        arrays[f"{hand}_delta"] = pa.FixedSizeListArray.from_arrays(
            pa.array(c["delta"][rows, h].reshape(-1).astype(np.float32)), 2)
    return pa.Table.from_arrays([arrays[n] for n in t.column_names], schema=t.schema)


def _row(e: int, s: int) -> int:
    return e * (T + 1) + s


Damage = Callable[[dict[str, np.ndarray], np.random.Generator], np.ndarray | None]


def _nan_state(c, rng):
    c["state"][_row(rng.integers(N_EP), rng.integers(T + 1)), rng.integers(70), 1] = np.nan


def _inf_delta(c, rng):
    r = _row(rng.integers(N_EP), rng.integers(T))
    c["delta"][r, 0, 0] = np.inf


def _big_delta(c, rng):
    r = _row(rng.integers(N_EP), rng.integers(T))
    c["active"][r, 0] = True
    c["index"][r, 0] = 3
    c["delta"][r, 0] = (0.05, 0.0)


def _idle_dirty(c, rng):
    r = _row(rng.integers(N_EP), rng.integers(T))
    c["active"][r] = (True, False)
    c["index"][r, 1] = 7


def _gap(c, rng):
    r = _row(rng.integers(N_EP), rng.integers(T))
    c["active"][r] = (True, True)
    c["index"][r] = (20, 24)
    c["delta"][r] = ((0.01, 0.0), (0.0, 0.01))


def _no_hand(c, rng):
    r = _row(rng.integers(N_EP), rng.integers(T))
    c["active"][r] = (False, False)
    c["index"][r] = 0
    c["delta"][r] = 0.0


def _index_range(c, rng):
    r = _row(rng.integers(N_EP), rng.integers(T))
    c["active"][r] = (True, False)
    c["index"][r] = (80, 0)
    c["delta"][r] = ((0.01, 0.0), (0.0, 0.0))


def _spacing(c, rng):
    c["state"][_row(rng.integers(N_EP), rng.integers(T + 1)), 30, 0] += 0.004


def _spacing_at_the_edge(c, rng):  # a straight chain within 0.1 % of the 2 % tolerance: inside
    r = _row(rng.integers(N_EP), rng.integers(T + 1))  # the float32 screen's margin, so float64
    sign = 1.0 if rng.random() < 0.5 else -1.0  # decides (either way)
    x = np.arange(70, dtype=np.float64) * 0.01 * (1 + sign * 0.02 * (1 + rng.uniform(-1e-3, 1e-3)))
    c["state"][r] = np.stack([x, np.zeros(70), np.full(70, 0.005)], axis=1).astype(np.float32)


def _below(c, rng):
    c["state"][_row(rng.integers(N_EP), rng.integers(T + 1)), :, 2] = -0.01


def _far(c, rng):
    c["state"][_row(rng.integers(N_EP), rng.integers(T + 1)), :, 0] += 6.0


def _timestamps(c, rng):
    e = rng.integers(N_EP)
    c["timestamp"][_row(e, 4)] = c["timestamp"][_row(e, 3)]


def _steps(c, rng):
    c["step"][_row(rng.integers(N_EP), rng.integers(1, T + 1))] += 1


def _action_on_last(c, rng):
    c["valid"][_row(rng.integers(N_EP), T)] = True


def _missing_action(c, rng):
    c["valid"][_row(rng.integers(N_EP), rng.integers(T))] = False


def _split_episode(c, rng):  # rows of one episode split by another: a continuity fault
    e = int(rng.integers(N_EP - 1))
    rows = np.arange(N_EP * (T + 1))
    a, b = _row(e, 0), _row(e + 1, 0)
    return np.r_[rows[:a], rows[a : a + 4], rows[b : b + T + 1], rows[a + 4 : b],
                 rows[b + T + 1 :]]


def _one_row_episode(c, rng):  # an episode cut to its first row
    e = int(rng.integers(N_EP))
    rows = np.arange(N_EP * (T + 1))
    return np.r_[rows[: _row(e, 1)], rows[_row(e + 1, 0) :]]


DAMAGES: list[Damage] = [_nan_state, _inf_delta, _big_delta, _idle_dirty, _gap, _no_hand,
                         _index_range, _spacing, _spacing_at_the_edge, _below, _far,
                         _timestamps, _steps, _action_on_last, _missing_action, _split_episode,
                         _one_row_episode]


@pytest.fixture(scope="module")
def base() -> pa.Table:
    return records_to_table([random_episode(e, T, seed=3) for e in range(N_EP)])


def _both(table: pa.Table, rules_of: dict[int, tuple[ActionRules, str]] | None = None
          ) -> tuple[list[str], list[str], StatsAccumulator, StatsAccumulator]:
    rules = ActionRules()
    a_acc, b_acc = StatsAccumulator(), StatsAccumulator()
    got = [str(v) for v in check_rows(table, "f.parquet", rules, b_acc, rules_of)]
    want = [str(v) for v in reference(table, "f.parquet", rules, a_acc, rules_of or {})]
    return got, want, b_acc, a_acc


def _same_stats(a: StatsAccumulator, b: StatsAccumulator) -> None:
    assert a.episodes == b.episodes and a.transitions == b.transitions
    assert a.split == b.split
    np.testing.assert_array_equal(a.grasp_index_hist, b.grasp_index_hist)
    assert list(_diff(a.to_dict(), b.to_dict(), "stats")) == []
    for k in a.fields:  # histograms exactly equal: the same arithmetic per value
        np.testing.assert_array_equal(a.fields[k].hist, b.fields[k].hist)


def test_a_clean_shard_reports_nothing_and_the_same_statistics(base: pa.Table) -> None:
    got, want, acc, ref = _both(base)
    assert got == want == []
    _same_stats(acc, ref)


@pytest.mark.parametrize("damage", DAMAGES, ids=[d.__name__.strip("_") for d in DAMAGES])
def test_each_damage_is_reported_as_episode_by_episode(base: pa.Table, damage: Damage) -> None:
    c = _cols(base)
    order = damage(c, np.random.default_rng(1))
    got, want, acc, ref = _both(_table(base, c, order))
    assert want or damage is _spacing_at_the_edge, "the damage must break a rule"
    assert got == want
    _same_stats(acc, ref)


def test_random_combinations_of_damage(base: pa.Table) -> None:
    rng = np.random.default_rng(7)
    for _ in range(40):
        c = _cols(base)
        order = None
        for k in rng.choice(len(DAMAGES), size=rng.integers(1, 4), replace=False):
            if DAMAGES[k] in (_split_episode, _one_row_episode):
                if order is None:
                    order = DAMAGES[k](c, rng)
            else:
                DAMAGES[k](c, rng)
        got, want, acc, ref = _both(_table(base, c, order))
        assert got == want
        _same_stats(acc, ref)


def test_each_episode_is_held_to_its_own_rules(base: pa.Table) -> None:
    strict = ActionRules(delta_max=0.010)  # most random deltas exceed 10 mm
    loose = ActionRules(delta_max=0.050)
    rules_of = {e: ((strict, "rules of input 'a'") if e % 3 else (loose, "sim rules"))
                for e in range(N_EP)}
    got, want, _, _ = _both(base, rules_of)
    assert got == want and any("rules of input 'a'" in g for g in got)
    assert not any("sim rules" in g for g in got)


def _two_pass_add(m: Moments, x: np.ndarray) -> None:
    """`Moments.add` as it was before its one-pass arithmetic: the mean, then the squared
    deviations from it (kept here as the reference the one-pass moments must match)."""
    xt = np.ascontiguousarray(np.asarray(x).reshape(-1, m.dims).T, dtype=np.float64)
    xt = xt[:, np.isfinite(xt).all(axis=0)]
    n_b = xt.shape[1]
    mean_b = xt.sum(axis=1) / n_b
    m2_b = np.square(xt - mean_b[:, None]).sum(axis=1)
    m._merge(n_b, mean_b, m2_b)
    m.minimum = np.minimum(m.minimum, xt.min(axis=1))
    m.maximum = np.maximum(m.maximum, xt.max(axis=1))
    bins = m.hist.shape[1]
    pos = np.clip((xt - m.lo) / (m.hi - m.lo) * bins, 0, bins - 1).astype(np.int64)
    for d in range(m.dims):
        m.hist[d] += np.bincount(pos[d], minlength=bins)


def test_one_pass_moments_equal_the_two_pass_reference() -> None:
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(50_000, 3)) * 0.3).astype(np.float32)
    x[5, 1] = np.nan
    a, b = Moments.empty(3, -2.0, 2.0), Moments.empty(3, -2.0, 2.0)
    _two_pass_add(a, x)
    b.add(x)
    assert a.count == b.count == 49_999
    np.testing.assert_array_equal(a.hist, b.hist)
    np.testing.assert_array_equal(a.minimum, b.minimum)
    np.testing.assert_allclose(a.mean_, b.mean_, rtol=1e-12)
    np.testing.assert_allclose(a.m2, b.m2, rtol=1e-10)


def test_add_episodes_of_a_subset(base: pa.Table) -> None:
    states = states_of(base)
    act, idx, dl = actions_of(base)
    starts, ends = episode_runs(scalar_view(base.column("episode_id")))
    pick = np.arange(len(starts)) % 2 == 0
    a, b = StatsAccumulator(), StatsAccumulator()
    add_episodes(a, states, act, idx, dl, starts[pick], ends[pick])
    for s, e in zip(starts[pick], ends[pick]):
        b.add_arrays(states[s:e], act[s : e - 1], idx[s : e - 1], dl[s : e - 1])
    _same_stats(a, b)
