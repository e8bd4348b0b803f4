"""The dataset's state rules applied to one recorded state, where the reader still knows its file.

The writer refuses an episode with one state under the table or with a stretched segment, and
ingest used to check only whole episodes afterwards: one point 2 mm under the table cost a
recording's 6 tuples, 26 of 4,297 states (0.6 %) all four MuJoCo recordings. Readers now check
each state as they read it, with the same rules (`dlo_data.checks.check_physics`, so the words
and bounds are the writer's), and treat a bad state like a flagged action: it is dropped, the
episode splits there, and the rejection names the recording's own file and row. The messages
say the bound, what was measured and which rope-profile key (and option) sets it.
"""

from __future__ import annotations

import numpy as np

from dlo_data.checks import Problem, check_physics
from dlo_data.ingest.rope_geometry import mm_hint
from dlo_data.records import ActionRules


def state_problem(state: np.ndarray, rules: ActionRules) -> Problem | None:
    """The first rule one (70, 3) state in metres breaks (spacing, below_table, workspace)."""
    return next(check_physics(np.asarray(state, dtype=np.float64)[None], rules), None)


def state_message(problem: Problem, state: np.ndarray, rules: ActionRules) -> str:
    """`problem`'s message with the bound it broke and the option that fits this rope."""
    return f"{problem.message}{rule_hint(problem.rule, state, rules)}"


def rule_hint(rule: str, state: np.ndarray, rules: ActionRules) -> str:
    """What bound a failed state rule used and which key / option changes it."""
    s = np.asarray(state, dtype=np.float64)
    mm = mm_hint(s)
    if rule == "below_table":
        return (f"; the bound is table_z_min = {rules.table_z_min:g} m (rope-profile key "
                f"table_z_min, option --table-z-min; --z-offset M lifts a recording whose table "
                f"is not at z = 0){mm}")
    if rule == "workspace":
        return (f"; the bound is workspace_radius = {rules.workspace_radius:g} m (rope-profile "
                f"key workspace_radius, option --workspace){mm}")
    if rule == "spacing":
        spacing = np.linalg.norm(np.diff(s, axis=0), axis=1)
        med = float(np.median(spacing))
        hint = (f"; this rope's median spacing is {med * 1000:.2f} mm: if that is its segment "
                f"length pass --segment-length {med:.5g} (rope-profile key segment_length)"
                if abs(med - rules.segment_length) > rules.spacing_tolerance
                * rules.segment_length else
                f"; the tolerance is spacing_tolerance = {rules.spacing_tolerance:g} (rope-profile"
                " key spacing_tolerance, option --spacing-tolerance; this state needs at least "
                f"{_needed(spacing, rules.segment_length):.2f})")
        return hint + mm
    return mm


def _needed(spacing: np.ndarray, segment_length: float) -> float:
    """A tolerance admitting every spacing of a state: the worst deviation, up to the next 0.01."""
    worst = float(np.max(np.abs(spacing - segment_length))) / segment_length
    return float(np.ceil(worst * 100 + 1e-9) / 100)
