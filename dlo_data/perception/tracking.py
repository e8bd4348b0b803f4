"""Tracking across frames: a recording is a sequence, and the previous state is the prior.

Between two rest frames one action moves the rope, so the last accepted state says a lot about
the next one (the registration idea of CDCPD / TrackDLO, kept to what a classical tracer can
use). `Tracker` perceives a recording's frames in order and uses the last accepted state:

- **end order**: the new state is numbered like the previous one (`resample.orient`), so the
  ends never swap along a recording, however the rope turns (per frame, without a prior, the end
  of smaller table x comes first, which flips when the rope turns past the y axis);
- **crossings**: the previous state, projected into the image, settles crossings whose pairings
  bend alike (`centreline._agree_with_prior`): a rope at rest keeps its crossings;
- **implausible jumps**: a state whose points (90 % of them) lie farther from the previous one
  than the actions since can move a rope at rest (`jump_problem`) is a wrong trace (a grain
  stripe of the rope's length, a second rope) and fails that frame, however plausible it looks
  on its own;
- **one bad frame never ends the track**: a failed frame is reported and skipped, the next frame
  is compared with the last accepted one (the bound widens with the actions since), and when
  two frames in a row agree with each other but not with the track, the track was the wrong one:
  it restarts from them (`reacquired`), so a single wrong accepted state cannot reject the rest
  of a recording.

Single images have no prior and take the per-frame path (`Perceiver.perceive` without
`previous`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from dlo_data.perception.numeric import row_norms

if TYPE_CHECKING:
    from dlo_data.perception.camera import CameraModel
    from dlo_data.perception.pipeline import Perceiver, PerceptionResult

SLACK_M = 0.05  # perception noise and settling on top of the action's own move
JUMP_QUANTILE = 0.9  # of per-point distances: a hand moving d moves no point of a rope at rest
# much farther than d, so 90 % of the points must stay within it (the rest: end and crossing
# noise of two traces); a median let a different lay of about the same place through


def jump_m(points: np.ndarray, previous: np.ndarray) -> float:
    """90th percentile of per-point distances (m) between two states, better end order."""
    p, q = np.asarray(points, np.float64), np.asarray(previous, np.float64)
    if p.shape != q.shape or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        return 0.0  # nothing to compare (shape and NaN are checked elsewhere)
    return min(_quantile(row_norms(p - q)), _quantile(row_norms(p[::-1] - q)))


def _quantile(d: np.ndarray, q: float = JUMP_QUANTILE) -> float:
    """np.quantile's linear rule for one small vector, without its generic machinery."""
    s = np.sort(d)
    pos = q * (len(s) - 1)
    i = min(int(pos), len(s) - 1)
    j = min(i + 1, len(s) - 1)
    return float(s[i] + (s[j] - s[i]) * (pos - i))


def plausible_move_m(max_step_m: float, steps: int = 1) -> float:
    """How far the typical point may move over `steps` actions of at most `max_step_m` each."""
    return max(int(steps), 1) * float(max_step_m) + SLACK_M


def jump_problem(points: np.ndarray, previous: np.ndarray | None, max_step_m: float,
                 steps: int = 1, previous_frame: int | None = None,
                 moved_m: float | None = None) -> str:
    """Why `points` cannot follow `previous` after `steps` actions ("" if it can).

    `moved_m`, when known, is how far the actions since `previous` moved a hand in total (the
    recording's own actions); otherwise every action counts as `max_step_m`."""
    if previous is None:
        return ""
    jump = jump_m(points, previous)
    bound = (float(moved_m) + SLACK_M) if moved_m is not None else \
        plausible_move_m(max_step_m, steps)
    if jump <= bound:
        return ""
    since = f"frame {previous_frame}" if previous_frame is not None else "the previous frame"
    what = (f"the recorded actions since move a hand {1000 * moved_m:.0f} mm"
            if moved_m is not None else
            f"{steps} action(s) of <= {1000 * max_step_m:.0f} mm can move a rope at rest")
    return (f"state jumps {1000 * jump:.0f} mm (90 % of points) from {since}, more than {what} "
            f"(+{1000 * SLACK_M:.0f} mm): a wrong trace")


class Tracker:
    """Perceives one recording's frames in order with the last accepted state as the prior.

    `check(points) -> str` is an extra per-state test (ingest: the store's rules); a non-empty
    answer fails the frame before it can become the prior. `counts` tallies what happened:
    accepted, failed (perception itself), jumped (rejected by the prior), reacquired,
    prior_decided (crossings the prior settled).
    """

    def __init__(self, perceiver: Perceiver, *, max_step_m: float = 0.25,
                 check: Callable[[np.ndarray], str] | None = None) -> None:
        self.perceiver = perceiver
        self.max_step_m = float(max_step_m)
        self.check = check
        self.state: np.ndarray | None = None  # last accepted state (the prior)
        self.frame: int | None = None  # its frame index
        self._candidate: tuple[np.ndarray, int | None] | None = None  # last jumped state
        self.counts: Counter[str] = Counter()

    def perceive(self, color: np.ndarray, depth: np.ndarray | None,
                 camera: CameraModel | None = None, *, frame: int | None = None,
                 file: str | None = None, moved_m: float | None = None) -> PerceptionResult:
        """The frame's result; its quality is failed (with the reason) when the frame cannot
        follow the track. `moved_m`: how far the recorded actions since the last accepted frame
        move a hand (None: `max_step_m` per frame elapsed)."""
        res = self.perceiver.perceive(color, depth, camera, self.state, file=file, frame=frame)
        q = res.quality
        if q.status == "fail":
            self.counts["failed"] += 1
            return res
        points = np.asarray(res.points, np.float64)
        problem = self.check(points) if self.check is not None else ""
        if problem:
            _fail(res, problem)
            self.counts["failed"] += 1
            return res
        if self.state is not None:
            steps = max(frame - self.frame, 1) if frame is not None and self.frame is not None \
                else 1
            q.jump_m = jump_m(points, self.state)
            jumped = jump_problem(points, self.state, self.max_step_m, steps, self.frame,
                                  moved_m)
            if jumped:
                if self._agrees_with_candidate(points, frame):
                    self.counts["reacquired"] += 1  # the track was wrong, not these frames
                else:
                    self._candidate = (points, frame)
                    _fail(res, jumped)
                    self.counts["jumped"] += 1
                    return res
        if q.prior_decided:
            self.counts["prior_decided"] += q.prior_decided
        self.counts["accepted"] += 1
        self.state, self.frame, self._candidate = points, frame, None
        return res

    def _agrees_with_candidate(self, points: np.ndarray, frame: int | None) -> bool:
        if self._candidate is None:
            return False
        cand, cand_frame = self._candidate
        steps = max(frame - cand_frame, 1) if frame is not None and cand_frame is not None else 1
        return not jump_problem(points, cand, self.max_step_m, steps)


def _fail(res: PerceptionResult, reason: str) -> None:
    q = res.quality
    q.status = "fail"
    q.reason = "; ".join(r for r in (reason, q.reason) if r)
