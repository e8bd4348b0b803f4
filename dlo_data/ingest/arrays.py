"""`dlo_data.ingest.from_arrays(...)`: arrays already in memory -> a validated dataset.

For a lab whose trajectories live in Python (a simulator's output, a motion-capture loader, a
dataframe) rather than in files: the arrays go through the same reader, rules, bounds, hook and
report as `dlo-data ingest --format states`, so what is kept, dropped and split is identical to
saving them as an .npz and ingesting that file. One recording:

    from dlo_data.ingest import from_arrays
    summary = from_arrays("ds", states,                # (T+1, N, 3), recording units
                          active=active, index=index,   # (T, 2) each
                          delta=delta,                  # (T, 2, 2), or target=(T, 2, 3)
                          timestamps=t,                 # optional (T+1,) seconds
                          units="mm", resample=True, source="real",
                          measured_by="motion-capture")

or several: `from_arrays("ds", recordings={"run_0": {"states": ..., "active": ...}, ...})`.
Any other action array goes in as `actions=` (or a recording's `"actions"`) and is mapped by
`action_hook="module:function"` (dlo_data/ingest/action_hook.py); further per-step arrays a hook
reads go in `extra=`. Keyword options are the rope-profile keys (`units`, `resample`, `z_offset`,
`source`, `measured_by`, rules, action bounds, `hook_lengths`; dlo_data/ingest/rope_profile.py);
`profile=` gives a whole `RopeProfile` they override.

The arrays are written once to a temporary .npz per recording and read back by the `states`
reader (so the same size limits apply: 64 MiB per array); messages name that file as
`<temporary folder>/<name>.npz` with the array and row. The dataset's manifest records
`source.src` as `from_arrays`. Returns the `IngestSummary`; an argument that cannot be an array
of numbers, a bad name or a bad option raises `IngestError` naming it.
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.rope_profile import RopeProfile

SOURCE_LABEL = "from_arrays"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_ARGS = ("active", "index", "delta", "target", "actions", "timestamps")


def _array(value: Any, what: str) -> np.ndarray:
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as e:
        raise IngestError(f"{what} is not an array ({type(e).__name__}: {e})",
                          reason="bad_option") from None
    if a.dtype.kind not in "biuf":
        raise IngestError(f"{what} has dtype {a.dtype}: an array of numbers is needed",
                          reason="bad_option")
    return a


def _recording(name: str, arrays: Mapping[str, Any], states_key: str) -> dict[str, np.ndarray]:
    if not isinstance(name, str) or not _NAME.match(name):
        raise IngestError(f"recording name {name!r}: letters, digits, '.', '_' or '-' (it "
                          "names the recording in the dataset)", reason="bad_option")
    if not isinstance(arrays, Mapping):
        raise IngestError(f"recording {name!r} is {type(arrays).__name__}, not a mapping of "
                          "array names to arrays", reason="bad_option")
    if states_key not in arrays:
        raise IngestError(f"recording {name!r} has no {states_key!r} array (it has "
                          f"{', '.join(map(str, arrays)) or 'nothing'})", reason="bad_option")
    out = {}
    for key, value in arrays.items():
        if not isinstance(key, str) or not _NAME.match(key):
            raise IngestError(f"recording {name!r}: array name {key!r} is not a plain name",
                              reason="bad_option")
        out[key] = _array(value, f"recording {name!r} array {key!r}")
    return out


def from_arrays(
    out: str | Path,
    states: Any = None,
    *,
    active: Any = None,
    index: Any = None,
    delta: Any = None,
    target: Any = None,
    actions: Any = None,
    timestamps: Any = None,
    extra: Mapping[str, Any] | None = None,
    name: str = "arrays",
    recordings: Mapping[str, Mapping[str, Any]] | None = None,
    profile: RopeProfile | None = None,
    strict: bool = False,
    rope: str | None = None,
    **options: Any,
) -> Any:
    """Ingest in-memory state arrays into a new dataset at `out` (see the module docstring)."""
    from dlo_data.ingest.pipeline import ingest

    try:
        prof = (profile or RopeProfile()).with_options(**options)
    except TypeError as e:  # an unknown keyword: name it like the profile loader does
        raise IngestError(f"from_arrays: {e}", reason="bad_option") from None
    given = {k: v for k, v in zip(_ARGS, (active, index, delta, target, actions, timestamps))
             if v is not None}
    if (states is None) == (recordings is None):
        raise IngestError("from_arrays needs states (one recording) or recordings (several), "
                          "not both and not neither", reason="bad_option")
    if recordings is None:
        one = {prof.states_key: states, **dict(extra or {})}
        for k, v in given.items():
            one[prof.actions_key if k == "actions" else
                prof.timestamps_key if k == "timestamps" else k] = v
        recordings = {name: one}
    elif given or extra:
        raise IngestError(f"from_arrays: {', '.join([*given, *(['extra'] if extra else [])])} "
                          "go inside each recording's mapping when recordings= is given",
                          reason="bad_option")
    if not isinstance(recordings, Mapping) or not recordings:
        raise IngestError("recordings must be a non-empty mapping of names to array mappings",
                          reason="bad_option")
    staged = {n: _recording(n, arrays, prof.states_key) for n, arrays in recordings.items()}
    with tempfile.TemporaryDirectory(prefix="dlo-from-arrays-") as tmp:
        folder = Path(tmp)
        savez: Any = np.savez  # its stubs type the ** of member arrays as its own keywords
        for n, arrays in staged.items():
            savez(folder / f"{n}.npz", **arrays)
        return ingest(folder, out, fmt="states", profile=prof, strict=strict, rope=rope,
                      source_label=SOURCE_LABEL)
