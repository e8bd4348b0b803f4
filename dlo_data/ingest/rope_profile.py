"""A rope profile: how one rope's recordings map onto the schema, and the rules its data obeys.

Real ropes and other labs' data differ from the paper's 70 x 10 mm rope: other point counts,
millimetres, a table at another height, simulated data. A profile (a TOML or JSON file given
with `--rope-profile`, each key also a `dlo-data ingest` option that overrides it) says:

    name = "mocap-1m"          # stored as rope_id (--rope overrides)
    units = "mm"               # unit of lengths in the recording: m, cm or mm (states, targets,
                               # deltas); perceived states are always metres
    resample = true            # any point count -> 70 points equally spaced by arc length
    z_offset = 0.004           # metres added to every recorded height (after units)
    source = "real"            # or "sim": what the episodes are marked as
    measured_by = "motion-capture"   # how the recorded states were measured: perception,
                               # motion-capture or simulation (the release card says so)
    segment_length = 0.01493   # rules the dataset records and `dlo-data validate` checks
    spacing_tolerance = 0.05
    workspace_radius = 5.0
    table_z_min = -0.001
    max_move = 0.25            # action bounds (m; a step beyond one is dropped and named):
    target_xy_max = 1.0        #   in-plane move, |x|, |y| of a target, target height range
    target_z_min = -0.05
    target_z_max = 0.5
    action_hook = "my_rig:to_rope_action"   # see dlo_data/ingest/action_hook.py
    hook_lengths = ["ee_pos"]  # further fields a hook reads that are lengths in `units`: the
                               # hook gets them in metres, like the fields the layout knows
    states_key = "states"      # --format states: the array names in the file
    actions_key = "actions"
    timestamps_key = "timestamps"
    states_columns = "1:31"    # --format states with rows (T+1, C): columns START:STOP of each
                               # row hold the points, x y z each (Obi rows: length, 10 points,
                               # poses ...); the hook still gets the whole row

The rules (segment length, tolerance, workspace, table bound) become the dataset's rules, the
way the writer records them for every dataset; the other keys are kept in the manifest's source.
The action bounds (`dlo_data.ingest.rope_action.ActionLimits`) are what ingest drops steps by;
unset keys keep the defaults shown, and every message that drops a step names its key.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.limits import read_text
from dlo_data.ingest.rope_action import LIMIT_KEYS, ActionLimits
from dlo_data.records import ActionRules

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
SOURCES = ("real", "sim")
MEASURED_BY = ("perception", "motion-capture", "simulation")
RULE_KEYS = ("segment_length", "spacing_tolerance", "workspace_radius", "table_z_min")


@dataclass(frozen=True)
class RopeProfile:
    name: str | None = None
    units: str = "m"
    resample: bool = False
    z_offset: float = 0.0
    source: str = "real"
    measured_by: str | None = None
    segment_length: float | None = None
    spacing_tolerance: float | None = None
    workspace_radius: float | None = None
    table_z_min: float | None = None
    max_move: float | None = None
    target_xy_max: float | None = None
    target_z_min: float | None = None
    target_z_max: float | None = None
    action_hook: str | None = None
    hook_lengths: tuple[str, ...] = ()
    states_key: str = "states"
    actions_key: str = "actions"
    timestamps_key: str = "timestamps"
    states_columns: str | None = None

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise IngestError(f"units {self.units!r}: expected one of {', '.join(UNITS)}",
                              reason="bad_option")
        if self.source not in SOURCES:
            raise IngestError(f"source {self.source!r}: expected real or sim", reason="bad_option")
        if self.measured_by is not None and self.measured_by not in MEASURED_BY:
            raise IngestError(f"measured_by {self.measured_by!r}: expected one of "
                              f"{', '.join(MEASURED_BY)}", reason="bad_option")
        for k in ("z_offset", *RULE_KEYS, *LIMIT_KEYS):
            v = getattr(self, k)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v)):
                raise IngestError(f"{k} must be a finite number, got {v!r}", reason="bad_option")
        for k in ("segment_length", "spacing_tolerance", "workspace_radius", "max_move",
                  "target_xy_max"):
            v = getattr(self, k)
            if v is not None and not v > 0:
                raise IngestError(f"{k} must be > 0, got {v!r}", reason="bad_option")
        for k in ("states_key", "actions_key", "timestamps_key"):
            v = getattr(self, k)
            if not isinstance(v, str) or not v:
                raise IngestError(f"{k} must be an array name, got {v!r}", reason="bad_option")
        if self.states_columns is not None:
            object.__setattr__(self, "states_columns", _columns_spec(self.states_columns))
        names = self.hook_lengths
        if isinstance(names, str) or not isinstance(names, (list, tuple)) or not all(
                isinstance(n, str) and n for n in names):
            raise IngestError(f"hook_lengths must be a list of field names, got {names!r}",
                              reason="bad_option")
        object.__setattr__(self, "hook_lengths", tuple(names))  # a TOML list, kept hashable
        lim = self.limits()
        if not lim.target_z_min < lim.target_z_max:
            raise IngestError(f"target_z_min ({lim.target_z_min:g}) must be below target_z_max "
                              f"({lim.target_z_max:g})", reason="bad_option")

    def columns(self) -> slice | None:
        """The point columns of a row array (`states_columns`), or None."""
        if self.states_columns is None:
            return None
        start, stop = (int(v) for v in self.states_columns.split(":"))
        return slice(start, stop)

    @property
    def scale(self) -> float:
        """Metres per recorded length unit."""
        return UNITS[self.units]

    def rules(self) -> ActionRules:
        """The dataset's rules: ingest's permissive action rules with this rope's geometry.

        A `max_move` beyond the permissive delta bound raises that bound with it, so a step
        ingest keeps is never refused by the writer afterwards."""
        base = ActionRules.permissive()
        base = replace(base, delta_max=max(base.delta_max, self.limits().max_move))
        return replace(base, **{k: float(getattr(self, k)) for k in RULE_KEYS
                                if getattr(self, k) is not None})

    def limits(self) -> ActionLimits:
        """The action bounds ingest drops steps by: the defaults with this profile's keys."""
        return replace(ActionLimits(), **{k: float(getattr(self, k)) for k in LIMIT_KEYS
                                          if getattr(self, k) is not None})

    def geometry(self) -> dict[str, Any]:
        """What the manifest's source records of how recordings were mapped (not the rules)."""
        out = {k: v for k, v in asdict(self).items() if k not in RULE_KEYS}
        out["hook_lengths"] = list(self.hook_lengths)  # as JSON reads it back (resume compares)
        return out

    def with_options(self, **options: Any) -> RopeProfile:
        """This profile with the command-line options that were given (None: not given)."""
        return replace(self, **{k: v for k, v in options.items() if v is not None})

    @classmethod
    def load(cls, path: str | Path) -> RopeProfile:
        p = Path(path)
        try:
            text = read_text(p, max_bytes=1 << 20)
        except IngestError as e:
            raise IngestError(e.reason, file=str(p), reason="bad_option") from None
        except OSError as e:
            raise IngestError(f"cannot read rope profile: {e.strerror or e}", file=str(p),
                              reason="bad_option") from None
        try:
            if p.suffix.lower() == ".json":
                doc = json.loads(text)
            else:
                try:
                    import tomllib
                except ImportError:  # pragma: no cover - Python 3.10
                    import tomli as tomllib  # type: ignore[no-redef]
                doc = tomllib.loads(text)
        except ValueError as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
            raise IngestError(f"rope profile is not valid {p.suffix.lstrip('.') or 'TOML'}: {e}",
                              file=str(p), reason="bad_option") from None
        if not isinstance(doc, dict):
            raise IngestError("rope profile must be a table of keys", file=str(p),
                              reason="bad_option")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise IngestError(f"unknown keys {', '.join(unknown)} in rope profile (known: "
                              f"{', '.join(sorted(known))})", file=str(p), reason="bad_option")
        try:
            return cls(**doc)
        except IngestError as e:
            raise IngestError(e.reason, file=str(p), reason="bad_option") from None
        except TypeError as e:
            raise IngestError(f"rope profile: {e}", file=str(p), reason="bad_option") from None


def _columns_spec(value: Any) -> str:
    """`states_columns` as "START:STOP" (a TOML/JSON [start, stop] list is accepted too)."""
    if isinstance(value, (list, tuple)) and len(value) == 2:
        value = f"{value[0]}:{value[1]}"
    parts = value.split(":") if isinstance(value, str) else []
    ok = len(parts) == 2 and all(p.strip().isdigit() for p in parts)
    if not ok or not int(parts[0]) < int(parts[1]):
        raise IngestError(f"states_columns {value!r}: expected START:STOP, the row columns "
                          "[START, STOP) holding the points (e.g. 1:31)", reason="bad_option")
    start, stop = int(parts[0]), int(parts[1])
    if (stop - start) % 3:
        raise IngestError(f"states_columns {value!r}: {stop - start} columns is not a multiple "
                          "of 3 (x, y, z per point)", reason="bad_option")
    return f"{start}:{stop}"
