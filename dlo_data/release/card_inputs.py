"""What the card says of each input: generated or ingested, and how its states were measured.

The card used to describe every sim input as a Newton generation run and every real one as the
authors' rig (SAM3 perception, quasi-static states), so a motion-capture recording or another
lab's MuJoCo rope got a false card. Each input is described from its own manifest, as copied
into the release's provenance (`release/build.py` `_provenance`): a generation recipe means
`dlo-data generate`; an ingest layout means `dlo-data ingest`, with the mapping the rope profile
recorded (`source.rope`: units, resampling, z offset, hook, action bounds, `measured_by`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dlo_data.ingest.rope_action import LIMIT_KEYS, ActionLimits

PERCEIVED = ("rgbd", "rosbag")  # layouts whose states always come from dlo-data's perception
PERCEIVED_OR_RECORDED = ("aloha-hdf5", "lerobot")  # perceived unless the file holds states
RECORDED_KEYS = {"aloha-hdf5": "`/rope_state`", "lerobot": "`observation.rope_state`"}
MEASURED = {"perception": "the recording lab's own camera perception",
            "motion-capture": "motion capture (markers on the rope)",
            "simulation": "a simulator (not dlo-data's)"}


@dataclass(frozen=True)
class InputStory:
    """One input as the card tells it."""

    origin: str  # "generated", "ingested" or "unknown" (neither recipe nor layout recorded)
    states_by: str  # "newton", "dlo-perception", "rig", "perception", "motion-capture",
    #                 "simulation" or "unknown"
    quasi_static: bool  # states recorded at rest after each action (the paper's setting)
    tags: tuple[str, ...]


def _is_default_mapping(rope: dict[str, Any]) -> bool:
    """Recorded in metres, 70 points, table at z = 0, no hook: the rig's tuples as they are."""
    return (rope.get("units", "m") == "m" and not rope.get("resample")
            and not rope.get("z_offset") and not rope.get("action_hook"))


def story(inp: dict[str, Any]) -> InputStory:
    """How the card describes one provenance input."""
    kind, fmt = inp.get("kind"), inp.get("format")
    rope = inp.get("rope") or {}
    measured = rope.get("measured_by")
    if inp.get("recipe") or inp.get("recipe_name"):
        return InputStory("generated", "newton", True, ("simulation", "newton-physics"))
    if not fmt:
        base = ("simulation",) if kind == "sim" else ("real-world",)
        return InputStory("unknown", "unknown", False, base)
    if measured is None and kind == "sim":
        measured = "simulation"
    if measured is None and fmt in PERCEIVED + PERCEIVED_OR_RECORDED:
        by = "dlo-perception"
    elif measured is None and fmt == "tuples" and kind == "real" and _is_default_mapping(rope):
        by = "rig"  # the authors' rig format as it is: the paper's perception, MPC runs
    else:
        by = measured or "unknown"
    tags: tuple[str, ...]
    if kind == "sim":
        tags = ("simulation",)
    elif by in ("dlo-perception", "rig", "perception"):
        tags = ("real-robot",)
    elif by == "motion-capture":
        tags = ("real-world", "motion-capture")
    else:
        tags = ("real-world",)
    return InputStory("ingested", by, by == "rig", tags)


def _hook(spec: str) -> str:
    return f"`{spec}`"


def mapping_text(rope: dict[str, Any]) -> str:
    """The sentences saying how an ingested input's recordings were mapped onto the schema."""
    parts = []
    units = rope.get("units", "m")
    if units != "m":
        parts.append(f"Lengths were recorded in {units} and converted to metres.")
    if rope.get("z_offset"):
        parts.append(f"{rope['z_offset']:+g} m was added to every recorded height, so the "
                     "table is at z = 0.")
    if rope.get("states_columns"):
        parts.append(f"The states were read from columns {rope['states_columns']} of each "
                     "recorded row (x, y, z per point).")
    if rope.get("resample"):
        parts.append("Each recorded state was resampled to 70 points equally spaced by arc "
                     "length from its first point to its last (grasp indices moved to the "
                     "point at the same arc length).")
    else:
        parts.append("The recorded states held 70 points.")
    hook = rope.get("action_hook")
    if hook:
        parts.append(f"Actions were mapped from the recording's own action fields by the hook "
                     f"{_hook(hook)} (not shipped with this release).")
    default = ActionLimits()
    changed = [f"`{k}` = {rope[k]:g} m" for k in LIMIT_KEYS
               if rope.get(k) is not None and float(rope[k]) != getattr(default, k)]
    if changed:
        parts.append(f"Action bounds other than the defaults: {', '.join(changed)}.")
    return " ".join(parts)


def states_text(s: InputStory, inp: dict[str, Any]) -> str:
    """Where an ingested input's states came from."""
    fmt, prof = inp.get("format"), inp.get("perception")
    if s.states_by == "rig":
        return ("The recordings already held 70-point rope states (the rig's `tuple_*.npz` "
                "files): the rig's perception ran SAM3 segmentation and interpolated 70 points "
                "along the rope from the depth of the segmented area (paper Sec. IV-A; median "
                "repeatability 3.5 mm).")
    if s.states_by == "dlo-perception":
        text = (f"Frames went through dlo-data's perception profile `{prof}` (copied into "
                "`profiles/`): segmentation of the rope in RGB, lift of the segmented pixels "
                "to 3D with the aligned depth, 70 points resampled along the rope.")
        if fmt in RECORDED_KEYS:
            text += (f" Recordings that held rope states ({RECORDED_KEYS[fmt]}) gave those "
                     "instead.")
        return text
    held = "The states are the recording's own (not perceived by dlo-data)"
    if s.states_by in MEASURED:
        return f"{held}, measured by {MEASURED[s.states_by]}."
    return (f"{held}; the input does not record how they were measured (the rope profile's "
            "`measured_by` says so).")
