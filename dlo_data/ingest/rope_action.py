"""The bimanual rope action as recordings state it, and its conversion to the stored form.

Recordings give a hand's action either as the schema's in-plane delta (dx, dy) or as the rig's
commanded target position of the grasped segment (`tgtA/tgtB`, `linkA/linkB`); a target becomes
delta = target[:2] - state[index][:2] once the state is known. Hand A is left (hand 0) and hand B
right (hand 1). An idle hand is NaN target / link -1 and is stored as index 0, delta (0, 0); a
target off the table is flagged, never stored (a 40 m "idle" target once cost 19 m:
docs/findings.md, 'Idle hands').
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from dlo_data.schema import HANDS, N_SEGMENTS

__all__ = ["HANDS"]  # re-exported: the hand order of u_t
RIG_HANDS = ("A", "B")  # rig naming: A = left, B = right


@dataclass(frozen=True)
class ActionLimits:
    """What a real rope action can be; anything beyond is flagged and the transition dropped."""

    max_delta_m: float = 0.25  # in-plane move of the grasped segment
    workspace_m: float = 1.0  # |x| and |y| of a target, table frame
    z_min_m: float = -0.05  # target height range
    z_max_m: float = 0.5


@dataclass(frozen=True)
class HandCommand:
    active: bool
    index: int = 0
    delta: tuple[float, float] | None = None  # metres, in-plane
    target: tuple[float, float, float] | None = None  # metres, table frame
    executed: bool = True


IDLE = HandCommand(active=False)


@dataclass(frozen=True)
class StepAction:
    """One transition's action; `problem` carries a flag found while parsing."""

    left: HandCommand
    right: HandCommand
    rc: int = 0
    timestamp: float | None = None
    problem: tuple[str, str] | None = None  # (reason, message)
    raw: Mapping[str, Any] | None = None  # the recording's own fields, for --action-hook


class RejectedAction(Exception):
    """A transition whose action is flagged; the reader drops it and splits the episode."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message


def resolve(
    step: StepAction, state: np.ndarray, limits: ActionLimits = ActionLimits()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(active (2,), index (2,), delta (2, 2)) of one transition leaving `state` (70, 3).

    Raises RejectedAction for rc != 0, a hand that did not execute, a bad index, a target off
    the table or too far from its segment, or a transition where no hand acts.
    """
    if step.problem is not None:
        raise RejectedAction(*step.problem)
    if step.rc != 0:
        raise RejectedAction("rc_nonzero", f"the rig reported return code {step.rc}")
    active = np.zeros(2, dtype=bool)
    index = np.zeros(2, dtype=np.int64)
    delta = np.zeros((2, 2), dtype=np.float64)
    for h, cmd in enumerate((step.left, step.right)):
        name = HANDS[h]
        if not cmd.active:
            continue
        if not cmd.executed:
            raise RejectedAction("not_executed", f"{name} hand was commanded but not executed")
        if not 0 <= cmd.index < N_SEGMENTS:
            raise RejectedAction(
                "bad_index", f"{name} grasp index {cmd.index} outside 0..{N_SEGMENTS - 1}"
            )
        if cmd.target is not None:
            t = np.asarray(cmd.target, dtype=np.float64)
            _check_target(name, t, limits)
            d = t[:2] - np.asarray(state, dtype=np.float64)[cmd.index, :2]
        elif cmd.delta is not None:
            d = np.asarray(cmd.delta, dtype=np.float64)
        else:
            raise RejectedAction("bad_action", f"{name} hand is active but has no delta or target")
        if not np.all(np.isfinite(d)):
            raise RejectedAction("bad_action", f"{name} delta {d.tolist()} is not finite")
        mag = float(np.hypot(*d))
        if mag > limits.max_delta_m:
            raise RejectedAction(
                "far_target",
                f"{name} hand moves segment {cmd.index} by {mag:.3f} m (> {limits.max_delta_m} m):"
                " not a rope action (an idle hand encoded as a far target?)",
            )
        active[h], index[h], delta[h] = True, cmd.index, d
    if not active.any():
        raise RejectedAction("no_hand", "neither hand acts in this transition")
    return active, index, delta


def _check_target(name: str, t: np.ndarray, limits: ActionLimits) -> None:
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise RejectedAction("bad_target", f"{name} target {t.tolist()} is not a finite 3-vector")
    mm = (" (the values look like millimetres: pass --units mm)"
          if float(np.abs(t).max()) > 20.0 else "")
    if abs(t[0]) > limits.workspace_m or abs(t[1]) > limits.workspace_m:
        raise RejectedAction(
            "far_target",
            f"{name} target ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m is outside the workspace "
            f"(|x|, |y| <= {limits.workspace_m} m): an idle hand encoded as a far target? "
            f"Idle hands must have a NaN target and link -1{mm}",
        )
    if not limits.z_min_m <= t[2] <= limits.z_max_m:
        raise RejectedAction(
            "far_target",
            f"{name} target z = {t[2]:.3f} m is outside the target height bounds "
            f"[{limits.z_min_m}, {limits.z_max_m}] m above the table (--z-offset shifts the "
            f"recording's heights){mm}",
        )


# --- parsers -------------------------------------------------------------------------------
def _float_or_nan(v: Any) -> float:
    if v is None:
        return math.nan
    return float(v)


def rig_hand(
    target: Any, link: Any, executed: Any = True
) -> tuple[HandCommand, tuple[str, str] | None]:
    """A hand from the rig's fields; (command, (reason, message) of a problem or None)."""
    t = np.array(
        [math.nan] * 3 if target is None else np.asarray(target, dtype=np.float64).reshape(-1)
    )
    link_i = int(link) if link is not None else -1
    has_target = t.size == 3 and bool(np.all(np.isfinite(t)))
    if link_i < 0:
        if np.any(np.isfinite(t)):
            return IDLE, ("far_target", (
                f"link is {link_i} (idle) but the target is {t.tolist()}: idle hands must have a "
                "NaN target (an idle hand encoded as a far target?)"
            ))
        return IDLE, None
    if not has_target:
        return IDLE, ("bad_target",
                      f"link {link_i} is grasped but the target {t.tolist()} is not finite")
    cmd = HandCommand(
        active=True, index=link_i, target=(float(t[0]), float(t[1]), float(t[2])),
        executed=bool(executed),
    )
    return cmd, None


def rig_step(fields: Mapping[str, Any], *, timestamp: float | None = None) -> StepAction:
    """A step from the rig's keys: tgtA/tgtB, linkA/linkB, optional execA/execB, rc, mode."""
    hands: list[HandCommand] = []
    problem: tuple[str, str] | None = None
    for h in RIG_HANDS:
        cmd, flag = rig_hand(fields.get(f"tgt{h}"), fields.get(f"link{h}", -1),
                             fields.get(f"exec{h}", True))
        if flag and problem is None:
            problem = (flag[0], f"hand {h}: {flag[1]}")
        hands.append(cmd)
    mode = fields.get("mode")
    if mode is not None and problem is None:
        mode = str(mode)
        want = {"A": (True, False), "B": (False, True), "bimanual": (True, True)}.get(mode)
        got = (hands[0].active, hands[1].active)
        if want is not None and want != got:
            problem = ("mode_mismatch", f"mode is {mode!r} but active hands (A, B) are {got}")
    rc = int(fields.get("rc", 0) or 0)
    return StepAction(hands[0], hands[1], rc=rc, timestamp=timestamp, problem=problem)


SCHEMA_KEYS = tuple(f"{h}_{k}" for h in HANDS for k in ("active", "index", "delta"))


def _strict_bool(value: Any, name: str) -> bool:
    """true/false (or 0/1); never Python truthiness, under which the string "false" is true."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise TypeError(f"{name} must be true or false, got {value!r}")


def _strict_int(value: Any, name: str) -> int:
    """A whole number (3 or 3.0), never a silently truncated 3.7 or a string."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise TypeError(f"{name} must be a whole number, got {value!r}")
    return int(value)


def schema_step(row: Mapping[str, Any]) -> StepAction:
    """A step in the schema's form: left_active/left_index/left_delta and right_* (metres).

    Raises KeyError/ValueError/TypeError on a malformed row; callers turn that into an
    IngestError naming the file and row.
    """
    hands = []
    for h in HANDS:
        if not _strict_bool(row[f"{h}_active"], f"{h}_active"):
            hands.append(IDLE)
            continue
        d = [float(x) for x in row[f"{h}_delta"]]
        if len(d) != 2:
            raise ValueError(f"{h}_delta must be [dx, dy], got {row[f'{h}_delta']!r}")
        hands.append(HandCommand(active=True, index=_strict_int(row[f"{h}_index"], f"{h}_index"),
                                 delta=(d[0], d[1])))
    ts = row.get("timestamp")
    return StepAction(hands[0], hands[1], timestamp=None if ts is None else float(ts))


def is_schema_row(row: Mapping[str, Any]) -> bool:
    return "left_active" in row or "right_active" in row


def is_rig_row(row: Mapping[str, Any]) -> bool:
    return any(k in row for k in ("tgtA", "tgtB", "linkA", "linkB"))
