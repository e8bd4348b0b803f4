"""The per-world phase machine's codes and the health test's fault bits, defined once.

The device kernels (`dlo_data/sim/kernels.py`) take them as Warp constants, the host
(`dlo_data/sim/batch.py`, the driver, progress bars) reads them from the phase and fault arrays;
both import them from here, so a code cannot mean one thing on the device and another on the
host. Plain integers: importing this module loads no Warp.
"""

from __future__ import annotations

# A world's episode: IDLE (parked) -> INIT_SETTLE (rope settles before step 0) -> per transition
# MANIP (grasp, move, release) then SETTLE (until quiet, then the state is recorded) -> DONE, or
# FAILED when the health test trips (the episode is regenerated with its next sub-seed).
IDLE, INIT_SETTLE, MANIP, SETTLE, DONE, FAILED = range(6)
PHASES = {"IDLE": IDLE, "INIT_SETTLE": INIT_SETTLE, "MANIP": MANIP, "SETTLE": SETTLE,
          "DONE": DONE, "FAILED": FAILED}

# Fault bits of the health test, OR-ed into a world's fault word.
FAULT_NONFINITE = 1
FAULT_BELOW_TABLE = 2
FAULT_FAR = 4
FAULT_STRETCH = 8
FAULT_JUMP = 16
FAULTS = {"FAULT_NONFINITE": FAULT_NONFINITE, "FAULT_BELOW_TABLE": FAULT_BELOW_TABLE,
          "FAULT_FAR": FAULT_FAR, "FAULT_STRETCH": FAULT_STRETCH, "FAULT_JUMP": FAULT_JUMP}
FAULT_NAMES = {
    FAULT_NONFINITE: "non-finite state",
    FAULT_BELOW_TABLE: "segment below the table",
    FAULT_FAR: "segment far outside the workspace",
    FAULT_STRETCH: "neighbouring segments pulled apart",
    FAULT_JUMP: "segment jumped (explosion)",
}


def fault_text(code: int) -> str:
    """The faults a fault word names, in words ("unknown" when it names none we know)."""
    return ", ".join(name for bit, name in FAULT_NAMES.items() if code & bit) or "unknown"
