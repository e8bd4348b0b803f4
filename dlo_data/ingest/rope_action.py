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


LIMIT_KEYS = ("max_move", "target_xy_max", "target_z_min", "target_z_max")
SENTINEL_M = 10.0  # a target this far from the table's origin is no hand's reach: a placeholder


@dataclass(frozen=True)
class ActionLimits:
    """What a real rope action can be; anything beyond is flagged and the transition dropped.

    The defaults fit the authors' rig (a 0.7 m rope on a 2 m table); another lab's rope or
    workspace sets each bound by the rope-profile key of the same name or its option
    (`--max-move`, `--target-xy-max`, `--target-z-min`, `--target-z-max`), and every message
    that rejects a step names the key it broke (`where`).
    """

    max_move: float = 0.25  # in-plane move of the grasped segment (m)
    target_xy_max: float = 1.0  # |x| and |y| of a commanded target, table frame (m)
    target_z_min: float = -0.05  # commanded target height range (m above the table)
    target_z_max: float = 0.5

    @staticmethod
    def where(*keys: str) -> str:
        """'rope-profile key k, option --k' for the message of a bound that rejected a step."""
        return (f"rope-profile key{'s' if len(keys) > 1 else ''} {'/'.join(keys)}, option"
                f"{'s' if len(keys) > 1 else ''} "
                + "/".join("--" + k.replace("_", "-") for k in keys))


@dataclass(frozen=True)
class HandCommand:
    active: bool
    index: int = 0
    delta: tuple[float, float] | None = None  # metres, in-plane
    target: tuple[float, float, float] | None = None  # metres, table frame
    executed: bool = True


IDLE = HandCommand(active=False)
DEFAULT_LIMITS = ActionLimits()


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
    step: StepAction, state: np.ndarray, limits: ActionLimits = DEFAULT_LIMITS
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
            _check_target(name, t, limits, state)
            d = t[:2] - np.asarray(state, dtype=np.float64)[cmd.index, :2]
        elif cmd.delta is not None:
            d = np.asarray(cmd.delta, dtype=np.float64)
        else:
            raise RejectedAction("bad_action", f"{name} hand is active but has no delta or target")
        if not np.all(np.isfinite(d)):
            raise RejectedAction("bad_action", f"{name} delta {d.tolist()} is not finite")
        mag = float(np.hypot(*d))
        if mag > limits.max_move:
            how = (f"its target ({t[0]:.3f}, {t[1]:.3f}) m is that far from the segment"
                   if cmd.target is not None else "the recorded delta says so")
            raise RejectedAction(
                "far_move",
                f"{name} hand moves segment {cmd.index} by {mag:.3f} m in the plane ({how}), more "
                f"than max_move = {limits.max_move:g} m; if this rope's moves are that long, "
                f"set {limits.where('max_move')}",
            )
        active[h], index[h], delta[h] = True, cmd.index, d
    if not active.any():
        raise RejectedAction("no_hand", "neither hand acts in this transition")
    return active, index, delta


def _check_target(name: str, t: np.ndarray, limits: ActionLimits, state: np.ndarray) -> None:
    """A commanded target inside the target bounds; the message says what was measured, which
    key to set, and guesses a cause only when the values themselves point to one."""
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise RejectedAction("bad_target", f"{name} target {t.tolist()} is not a finite 3-vector")
    big = float(np.abs(t).max())
    mm = " (the values look like millimetres: pass --units mm)" if big > 20.0 else ""
    sentinel = ("; a target this far is no hand's reach: an idle hand encoded as a far target? "
                "Idle hands must have a NaN target and link -1"
                if max(abs(t[0]), abs(t[1])) >= SENTINEL_M else "")
    if abs(t[0]) > limits.target_xy_max or abs(t[1]) > limits.target_xy_max:
        raise RejectedAction(
            "far_target",
            f"{name} target ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m is outside the workspace "
            f"of targets, |x|, |y| <= target_xy_max = {limits.target_xy_max:g} m; if this rig "
            f"reaches that far, set {limits.where('target_xy_max')}{sentinel}{mm}",
        )
    if not limits.target_z_min <= t[2] <= limits.target_z_max:
        zmin = float(np.min(np.asarray(state, dtype=np.float64)[:, 2]))
        offset = (f"; the rope itself lies {zmin:+.3f} m from the table (z = 0): if the "
                  f"recording's table is not at z = 0, --z-offset {-zmin:.4g} moves it there"
                  if abs(zmin) > 0.01 else "")
        raise RejectedAction(
            "target_height",
            f"{name} target height z = {t[2]:.3f} m is outside [target_z_min, target_z_max] = "
            f"[{limits.target_z_min:g}, {limits.target_z_max:g}] m above the table; if this "
            f"rig's hands work there, set {limits.where('target_z_min', 'target_z_max')}"
            f"{offset}{mm}",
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
    t = np.array([math.nan] * 3 if target is None else real_vector(target, "target").reshape(-1))
    link_i = strict_int(link, "link") if link is not None else -1
    has_target = t.size == 3 and bool(np.all(np.isfinite(t)))
    if link_i < 0:
        if np.any(np.isfinite(t)):
            return IDLE, ("idle_with_target", (
                f"link is {link_i} (idle) but the target is {t.tolist()}: idle hands must have a "
                "NaN target (an idle hand encoded as a far target?)"
            ))
        return IDLE, None
    if not has_target:
        return IDLE, ("bad_target",
                      f"link {link_i} is grasped but the target {t.tolist()} is not finite")
    cmd = HandCommand(
        active=True, index=link_i, target=(float(t[0]), float(t[1]), float(t[2])),
        executed=strict_bool(executed, "exec"),
    )
    return cmd, None


def rig_step(fields: Mapping[str, Any], *, timestamp: float | None = None) -> StepAction:
    """A step from the rig's keys: tgtA/tgtB, linkA/linkB, optional execA/execB, rc, mode.

    Fields are parsed strictly (issue 33): execA "false" or 2 and a grasp link 3.7 raise
    TypeError naming the field (the caller drops the step or the recording), never truthiness
    or truncation."""
    hands: list[HandCommand] = []
    problem: tuple[str, str] | None = None
    for h in RIG_HANDS:
        try:
            cmd, flag = rig_hand(fields.get(f"tgt{h}"), fields.get(f"link{h}", -1),
                                 fields.get(f"exec{h}", True))
        except TypeError as e:  # name the rig's own field: "linkA must be a whole number"
            for k in ("target", "link", "exec"):
                if str(e).startswith(k + " "):
                    rig = {"target": "tgt", "link": "link", "exec": "exec"}[k]
                    raise TypeError(f"{rig}{h}{str(e)[len(k):]}") from None
            raise
        if flag and problem is None:
            problem = (flag[0], f"hand {h}: {flag[1]}")
        hands.append(cmd)
    mode = fields.get("mode")
    if mode is not None and problem is None:
        mode = str(mode)
        want = {"A": (True, False), "B": (False, True), "bimanual": (True, True)}.get(mode)
        got = (hands[0].active, hands[1].active)
        if want is None:  # the rig writes only these (docs/findings.md); another value is
            # another encoding, whose links may not mean what ours do (issue 33's re-run)
            problem = ("mode_mismatch", f"mode is {mode[:40]!r}, not one of A, B, bimanual "
                       f"(active hands (A, B) are {got})")
        elif want != got:
            problem = ("mode_mismatch", f"mode is {mode!r} but active hands (A, B) are {got}")
    rc = strict_int(fields.get("rc", 0) if fields.get("rc") is not None else 0, "rc")
    return StepAction(hands[0], hands[1], rc=rc, timestamp=timestamp, problem=problem)


SCHEMA_KEYS = tuple(f"{h}_{k}" for h in HANDS for k in ("active", "index", "delta"))


def strict_bool(value: Any, name: str) -> bool:
    """true/false (or 0/1, numpy's too); never Python truthiness, under which the string
    "false" is true."""
    if isinstance(value, np.generic) or (isinstance(value, np.ndarray) and value.ndim == 0):
        value = value.item()  # a numpy scalar: its Python value (and repr, for the message)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer, float, np.floating)) and value in (0, 1):
        return bool(value)
    raise TypeError(f"{name} must be true or false, got {value!r}")


def strict_int(value: Any, name: str) -> int:
    """A whole number (3 or 3.0, numpy's too), never a silently truncated 3.7 or a string."""
    if isinstance(value, np.generic) or (isinstance(value, np.ndarray) and value.ndim == 0):
        value = value.item()  # a numpy scalar: its Python value (and repr, for the message)
    if (isinstance(value, (bool, np.bool_))
            or not isinstance(value, (int, np.integer, float, np.floating))
            or not math.isfinite(value) or value != int(value)):
        raise TypeError(f"{name} must be a whole number, got {value!r}")
    return int(value)


def real_vector(value: Any, name: str) -> np.ndarray:
    """float64 values of a real array; a complex, string or object array is an error (numpy
    would drop an imaginary part with only a warning)."""
    a = np.asarray(value)
    if a.dtype.kind not in "biuf":
        raise TypeError(f"{name} must hold real numbers, got dtype {a.dtype}")
    return a.astype(np.float64)


def strict_float(value: Any, name: str) -> float:
    """A real number; a string ("0.01"), a bool or a complex is an error, not converted."""
    if isinstance(value, np.generic) or (isinstance(value, np.ndarray) and value.ndim == 0):
        value = value.item()  # a numpy scalar: its Python value (and repr, for the message)
    if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, np.integer, float, np.floating)):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    return float(value)


def schema_step(row: Mapping[str, Any]) -> StepAction:
    """A step in the schema's form: left_active/left_index/left_delta and right_* (metres).

    Raises KeyError/ValueError/TypeError on a malformed row; callers turn that into an
    IngestError naming the file and row.
    """
    hands = []
    for h in HANDS:
        if not strict_bool(row[f"{h}_active"], f"{h}_active"):
            hands.append(IDLE)
            continue
        raw = row[f"{h}_delta"]
        if isinstance(raw, (str, bytes)):
            raise TypeError(f"{h}_delta must be [dx, dy], got {raw!r}")
        d = [strict_float(x, f"{h}_delta") for x in raw]
        if len(d) != 2:
            raise ValueError(f"{h}_delta must be [dx, dy], got {row[f'{h}_delta']!r}")
        hands.append(HandCommand(active=True, index=strict_int(row[f"{h}_index"], f"{h}_index"),
                                 delta=(d[0], d[1])))
    ts = row.get("timestamp")
    return StepAction(hands[0], hands[1], timestamp=None if ts is None else float(ts))


def is_schema_row(row: Mapping[str, Any]) -> bool:
    return "left_active" in row or "right_active" in row


def is_rig_row(row: Mapping[str, Any]) -> bool:
    return any(k in row for k in ("tgtA", "tgtB", "linkA", "linkB"))
