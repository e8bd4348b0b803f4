"""Splits: deterministic, disjoint, stratified by (source, rope), real runs kept whole."""

from __future__ import annotations

from collections import Counter

import pytest

from dlo_data.errors import DloDataError
from dlo_data.release.splits import SPLITS, SplitItem, plan_splits


def _items() -> list[SplitItem]:
    items = [SplitItem(e, ("sim", "sim"), f"sim:{e}") for e in range(300)]
    # 40 real runs of 1..5 episodes on two ropes: a run is a group
    e = 300
    for run in range(40):
        rope = "blue" if run % 2 else "white"
        for _ in range(1 + run % 5):
            items.append(SplitItem(e, ("real", rope), f"real:run{run}"))
            e += 1
    return items


def test_same_input_same_plan_and_seed_changes_it() -> None:
    items = _items()
    a, b = plan_splits(items), plan_splits(list(reversed(items)))
    assert a.assignment == b.assignment  # input order does not matter
    assert plan_splits(items, seed=1).assignment != a.assignment


def test_disjoint_and_covering() -> None:
    items = _items()
    plan = plan_splits(items)
    ids = [e for s in SPLITS for e in plan.ids(s)]
    assert len(ids) == len(set(ids)) == len(items)


def test_stratified_shares() -> None:
    plan = plan_splits(_items())
    sim = Counter(plan.assignment[e] for e in range(300))
    assert sim["test"] == 30 and sim["validation"] == 15 and sim["train"] == 255
    for stratum, counts in plan.strata.items():
        n = sum(counts.values())
        assert abs(counts["test"] - 0.1 * n) <= 5, (stratum, counts)  # within one run's size


def test_real_runs_stay_whole() -> None:
    items = _items()
    plan = plan_splits(items)
    by_group: dict[str, set[str]] = {}
    for it in items:
        by_group.setdefault(it.group, set()).add(plan.assignment[it.episode_id])
    assert all(len(s) == 1 for s in by_group.values())
    real_test = {it.group for it in items if it.stratum[0] == "real"
                 and plan.assignment[it.episode_id] == "test"}
    assert real_test  # runs do reach the test split


def test_one_huge_run_does_not_fill_test() -> None:
    items = [SplitItem(e, ("real", "blue"), "run0") for e in range(50)]
    items += [SplitItem(50 + e, ("real", "blue"), f"run{e + 1}") for e in range(10)]
    plan = plan_splits(items)
    assert len(set(plan.assignment[e] for e in range(50))) == 1
    assert plan.assignment[0] == "train"


def test_bad_shares_refused() -> None:
    with pytest.raises(DloDataError, match="shares"):
        plan_splits(_items(), test_share=0.6, val_share=0.5)


def test_warnings_name_one_run_all_in_train_and_the_episode_option() -> None:
    from dlo_data.release.splits import split_warnings

    one_run = [SplitItem(e, ("real", "blue"), "real:run0") for e in range(12)]
    sim = [SplitItem(100 + e, ("sim", "sim"), f"sim:{e}") for e in range(40)]
    plan = plan_splits(one_run + sim)
    assert {plan.assignment[it.episode_id] for it in one_run} == {"train"}
    (w,) = split_warnings(one_run + sim, plan)  # nothing to say about sim
    assert w.startswith("real: no test or validation split") and "1 run(s)" in w
    assert "--group-real-by episode" in w and "correlated" in w
    by_episode = [SplitItem(e, ("real", "blue"), f"real:episode:{e}") for e in range(12)]
    plan = plan_splits(by_episode + sim, real_unit="episode")
    assert "test" in {plan.assignment[it.episode_id] for it in by_episode}
    assert plan.rule()["real_unit"] == "episode"
    (w,) = split_warnings(by_episode + sim, plan)
    assert "split by episode" in w and "optimistic" in w
