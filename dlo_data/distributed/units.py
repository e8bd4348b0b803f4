"""Cutting a run into units: contiguous episode ranges, fixed by (recipe, seed, episode ids).

A unit's content never depends on which worker runs it, when, or how often, so a retried or
duplicated unit yields the same episodes and the driver can drop duplicates by episode id.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class Unit:
    unit_id: int
    episodes: tuple[int, ...]


# A unit of W episodes on W worlds waits for its slowest world (a long settle, a regenerated
# episode): on an H100 at W = 256 such a unit ran at 71 tr/s where the same worlds refilled
# episode by episode ran at 192 tr/s. Several rounds per unit keep worlds refilled and leave one
# tail per unit instead of one per round.
ROUNDS_PER_UNIT = 4


def default_unit_size(n_episodes: int, worlds: int, actors: int) -> int:
    """Episodes per unit: ROUNDS_PER_UNIT rounds of `worlds`, but no more than every actor's share
    (so no actor sits idle while another holds the whole run)."""
    share = -(-n_episodes // max(actors, 1))
    return max(1, min(ROUNDS_PER_UNIT * max(worlds, 1), share))


def make_units(episodes: Iterable[int], unit_size: int) -> list[Unit]:
    """Group sorted episode ids into units of at most `unit_size` episodes."""
    if unit_size < 1:
        raise ValueError("unit_size must be >= 1")
    ids = sorted(int(e) for e in episodes)
    return [
        Unit(i // unit_size, tuple(ids[i : i + unit_size])) for i in range(0, len(ids), unit_size)
    ]
