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


def make_units(episodes: Iterable[int], unit_size: int) -> list[Unit]:
    """Group sorted episode ids into units of at most `unit_size` episodes."""
    if unit_size < 1:
        raise ValueError("unit_size must be >= 1")
    ids = sorted(int(e) for e in episodes)
    return [
        Unit(i // unit_size, tuple(ids[i : i + unit_size])) for i in range(0, len(ids), unit_size)
    ]
