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

    def ids(self, split: str) -> list[int]:
        return sorted(e for e, s in self.assignment.items() if s == split)

    def rule(self) -> dict[str, Any]:
        return {
            "seed": self.seed, "test_share": self.test_share, "val_share": self.val_share,
            "unit": "episode", "stratified_by": ["source", "rope_id"],
            "groups": "real: episodes of one run (episode meta run_id/run) or else one recording "
                      "(recipe_id) stay in one split; sim: each episode is its own group",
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
) -> SplitPlan:
    """Assign each item to train/validation/test; the same input always gives the same plan."""
    if not (0 <= test_share < 1 and 0 <= val_share < 1 and test_share + val_share < 1):
        raise DloDataError(f"split shares must be in [0, 1) and sum below 1 (test {test_share}, "
                           f"validation {val_share})")
    ids = [it.episode_id for it in items]
    if len(set(ids)) != len(ids):
        raise DloDataError("an episode id appears twice in the split input")
    plan = SplitPlan(seed=seed, test_share=test_share, val_share=val_share)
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
