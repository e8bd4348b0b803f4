"""Agreement of a frame's state with the previous frame of its recording (tracking prior).

A recording is a sequence: between two rest frames one action moves the rope, so no point of an
inextensible rope at rest moves much farther than the grasped segment did. A traced state whose
typical point lies farther than that from the previous frame's state is a wrong trace (a grain
stripe of about the rope's length, a second rope), however plausible it looks on its own frame:
it is failed, never stored as ok (issue 22, "agreement with the previous frame"). The check
uses the better of the two end orders, so it never depends on which end perception numbered
first; `orient` (resample.py) then keeps the previous frame's end order.
"""

from __future__ import annotations

import numpy as np

SLACK_M = 0.05  # perception noise and settling on top of the action's own move


def jump_m(points: np.ndarray, previous: np.ndarray) -> float:
    """Median per-point distance (m) between two states, under the better end order."""
    p, q = np.asarray(points, np.float64), np.asarray(previous, np.float64)
    if p.shape != q.shape or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        return 0.0  # nothing to compare (shape and NaN are checked elsewhere)
    direct = np.median(np.linalg.norm(p - q, axis=1))
    flipped = np.median(np.linalg.norm(p[::-1] - q, axis=1))
    return float(min(direct, flipped))


def plausible_move_m(max_step_m: float, steps: int = 1) -> float:
    """How far the typical point may move over `steps` actions of at most `max_step_m` each."""
    return max(int(steps), 1) * float(max_step_m) + SLACK_M


def jump_problem(points: np.ndarray, previous: np.ndarray | None, max_step_m: float,
                 steps: int = 1, previous_frame: int | None = None) -> str:
    """Why `points` cannot follow `previous` after `steps` actions ("" if it can)."""
    if previous is None:
        return ""
    jump = jump_m(points, previous)
    bound = plausible_move_m(max_step_m, steps)
    if jump <= bound:
        return ""
    since = f"frame {previous_frame}" if previous_frame is not None else "the previous frame"
    return (f"state jumps {1000 * jump:.0f} mm (median point) from {since}, more than "
            f"{steps} action(s) of <= {1000 * max_step_m:.0f} mm can move a rope at rest "
            f"(+{1000 * SLACK_M:.0f} mm): a wrong trace")
