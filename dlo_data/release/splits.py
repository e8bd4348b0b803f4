"""Deterministic train / validation / test splits by episode, stratified, groups kept whole.

A split must never leak: episodes of one real MPC run (or one recording) are strongly correlated,
so they go to one split together. Assignment is a pure function of (seed, stratum, group key):
groups are ordered by a hash and the first ones fill the test share, the next the validation
share, the rest train. Hash order (not input order) keeps a split stable when data is appended.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from dlo_data.errors import DloDataError

SPLITS = ("train", "validation", "test")
DEFAULT_TEST_SHARE = 0.10  # the paper holds out 10 % of its episodes (Sec. IV-A)
DEFAULT_VAL_SHARE = 0.05


@dataclass(frozen=True)
class SplitItem:
    """One episode to place: its id, the stratum it belongs to, the group that stays whole."""

    episode_id: int
    stratum: tuple[str, ...]
    group: str
    transitions: int = 0


@dataclass
class SplitPlan:
    """Where every episode went, plus the rule that put it there (recorded in the manifest)."""

    assignment: dict[int, str] = field(default_factory=dict)
    seed: int = 0
    test_share: float = DEFAULT_TEST_SHARE
    val_share: float = DEFAULT_VAL_SHARE
    strata: dict[str, dict[str, int]] = field(default_factory=dict)
    real_unit: str = "run"  # "run": a real run / recording stays whole; "episode": no grouping

    def ids(self, split: str) -> list[int]:
        return sorted(e for e, s in self.assignment.items() if s == split)

    def rule(self) -> dict[str, Any]:
        return {
            "seed": self.seed, "test_share": self.test_share, "val_share": self.val_share,
            "unit": "episode", "stratified_by": ["source", "rope_id"],
            "groups": ("real: episodes of one run (episode meta run_id/run) or else one "
                       "recording (recipe_id) stay in one split; sim: each episode is its own "
                       "group" if self.real_unit == "run" else
                       "every episode is its own group (real runs split by episode: episodes "
                       "of one run are correlated)"),
            "real_unit": self.real_unit,
            "order": "groups by sha256(seed:stratum:group); a group joins test (then validation) "
                     "while that brings the split closer to its share, else train",
            "episodes_per_stratum": self.strata,
        }


def _rank(seed: int, stratum: tuple[str, ...], group: str) -> str:
    return hashlib.sha256(f"{seed}:{'/'.join(stratum)}:{group}".encode()).hexdigest()


def plan_splits(
    items: Sequence[SplitItem],
    *,
    test_share: float = DEFAULT_TEST_SHARE,
    val_share: float = DEFAULT_VAL_SHARE,
    seed: int = 0,
    real_unit: str = "run",
) -> SplitPlan:
    """Assign each item to train/validation/test; the same input always gives the same plan."""
    if not (0 <= test_share < 1 and 0 <= val_share < 1 and test_share + val_share < 1):
        raise DloDataError(f"split shares must be in [0, 1) and sum below 1 (test {test_share}, "
                           f"validation {val_share})")
    ids = [it.episode_id for it in items]
    if len(set(ids)) != len(ids):
        raise DloDataError("an episode id appears twice in the split input")
    plan = SplitPlan(seed=seed, test_share=test_share, val_share=val_share, real_unit=real_unit)
    by_stratum: dict[tuple[str, ...], dict[str, list[SplitItem]]] = {}
    for it in items:
        by_stratum.setdefault(it.stratum, {}).setdefault(it.group, []).append(it)
    for stratum in sorted(by_stratum):
        groups = by_stratum[stratum]
        n = sum(len(g) for g in groups.values())
        targets = {"test": round(test_share * n), "validation": round(val_share * n)}
        counts = dict.fromkeys(SPLITS, 0)
        for key in sorted(groups, key=lambda g: _rank(seed, stratum, g)):
            members = groups[key]
            split = "train"
            for cand in ("test", "validation"):
                # Take the group unless that leaves the split further from its target than it
                # is now: a run larger than twice the remaining share stays in train.
                gap = targets[cand] - counts[cand]
                if gap > 0 and abs(gap - len(members)) <= gap:
                    split = cand
                    break
            counts[split] += len(members)
            for it in members:
                plan.assignment[it.episode_id] = split
        plan.strata["/".join(stratum)] = counts
    return plan


def split_warnings(items: Sequence[SplitItem], plan: SplitPlan) -> list[str]:
    """What a user must know before trusting the splits, one line each (release and card).

    A real run stays whole, so with one run (or runs larger than the shares) a config has no
    test or validation episodes at all; and a split by episode puts correlated episodes of one
    run on both sides.
    """
    out = []
    by_source: dict[str, list[SplitItem]] = {}
    for it in items:
        by_source.setdefault(it.stratum[0], []).append(it)
    for source, its in by_source.items():
        want = [s for s, share in (("test", plan.test_share), ("validation", plan.val_share))
                if share > 0]
        got = {plan.assignment[it.episode_id] for it in its}
        missing = [s for s in want if s not in got]
        groups = len({it.group for it in its})
        if missing and source == "real" and plan.real_unit == "run":
            out.append(
                f"{source}: no {' or '.join(missing)} split: its {len(its):,} episodes come from "
                f"{groups:,} run(s) and a run stays whole in one split, so "
                f"{'all go' if got == {'train'} else 'they went'} to "
                f"{' and '.join(s for s in SPLITS if s in got)}. For an episode-level split use "
                "--group-real-by episode (episodes of one run are correlated; held-out scores "
                "then read optimistic).")
        elif missing:
            out.append(f"{source}: no {' or '.join(missing)} split ({len(its):,} episodes are "
                       "too few for the shares).")
        if source == "real" and plan.real_unit == "episode" and got - {"train"}:
            out.append(
                f"{source}: split by episode (--group-real-by episode): episodes of one run "
                "share the rope, the session and consecutive states, so validation and test are "
                "correlated with train; treat scores on them as optimistic, not as "
                "generalisation to new runs.")
    return out
