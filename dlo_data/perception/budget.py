"""Bounded work per frame: a deadline the slow stages check, and the working image size.

A cluttered 4000 x 3000 photo once ran for 13 CPU-minutes in crossing resolution and stalled a
whole ingest (issue 22, point 7). Every stage whose cost grows with the scene (skeleton walk,
crossing search, piece joining) calls `Deadline.check` in its loops; past the budget the frame
is reported as failed ("time budget ... exceeded in <stage>") and skipped, never waited for.
Images larger than the working size are downscaled first, so pixel work is bounded too.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


class BudgetExceeded(Exception):
    """Raised inside perception when a frame ran past its time budget; caught by the pipeline."""

    def __init__(self, stage: str, seconds: float, budget_s: float) -> None:
        super().__init__(f"time budget {budget_s:g} s exceeded in {stage} ({seconds:.2f} s)")
        self.stage = stage


@dataclass
class Deadline:
    """Wall-clock budget of one frame; `budget_s <= 0` means unbounded."""

    budget_s: float
    start: float = 0.0

    def __post_init__(self) -> None:
        self.start = self.start or time.perf_counter()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def check(self, stage: str) -> None:
        if self.budget_s > 0:
            t = self.elapsed
            if t > self.budget_s:
                raise BudgetExceeded(stage, t, self.budget_s)


UNBOUNDED = Deadline(0.0)


def working_scale(height: int, width: int, max_side_px: int) -> float:
    """Factor (<= 1) that brings an image's long side down to `max_side_px` (0: never scale)."""
    long_side = max(height, width)
    if max_side_px <= 0 or long_side <= max_side_px:
        return 1.0
    return max_side_px / long_side
