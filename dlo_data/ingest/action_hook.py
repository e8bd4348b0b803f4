"""`--action-hook`: a user function that maps a recording's own action into the rope action.

Recordings of other rigs state actions as forces, end-effector poses or joint targets. A hook is
named `module:function` (an importable module) or `path/to/file.py:function`, and is called once
per transition:

    def to_rope_action(fields: Mapping[str, Any], state: np.ndarray) -> Mapping | None:
        ...

`fields` is the recording's own record of the step: a tuple file's arrays (`tuples`), the JSON
row of `actions.jsonl` / `frames.jsonl` (`rgbd`), or row k of a state-array file's arrays with
`action`, `step`, `time` and `<states>_next` (`states`; see dlo_data/ingest/states.py).
`state` is the (70, 3) state in metres the action leaves (after --units, --z-offset and
--resample). Every length the hook sees is in metres (SI after --units), as the state: the
points a layout knows (`s_obs`, `s_next`, `tgtA`/`tgtB`, `target`, the states array and
`<states>_next`) with --units and --z-offset applied, deltas (`delta`, `left_delta`,
`right_delta`) and the rope profile's `hook_lengths` with --units; they keep the recorded point
count (only `state` is resampled) and arrive as float64 arrays. Other fields (forces,
quaternions, flags, `time` in seconds) are passed as recorded. The hook returns the action in
the schema's form, in metres and indices of the 70 stored points:

    {"left_active": True, "left_index": 12, "left_delta": [0.01, -0.004],
     "right_active": False}

or None to drop the transition (reported as `hook_dropped`; the episode splits there). An
exception in the hook drops the transition as `hook_error` with the exception's message. The
hook is loaded in every worker process, so it must be importable there (or named by file path).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable, Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.rope_action import RejectedAction, StepAction, schema_step

HOOK_LAYOUTS = ("tuples", "rgbd", "states")

ActionHook = Callable[[Mapping[str, Any], np.ndarray], "Mapping[str, Any] | None"]


@lru_cache(maxsize=8)
def load_hook(spec: str) -> ActionHook:
    """The function `spec` names; IngestError naming --action-hook if it cannot be loaded."""
    module_name, sep, func = spec.rpartition(":")
    if not sep or not module_name or not func:
        raise IngestError(f"--action-hook {spec!r}: expected module:function or "
                          "file.py:function", reason="bad_option")
    try:
        if module_name.endswith(".py"):
            path = Path(module_name)
            loader = importlib.util.spec_from_file_location(f"_dlo_hook_{path.stem}", path)
            if loader is None or loader.loader is None or not path.is_file():
                raise ImportError(f"no such file {path}")
            module = importlib.util.module_from_spec(loader)
            loader.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
        fn = getattr(module, func)
    except (ImportError, AttributeError, SyntaxError) as e:
        raise IngestError(f"--action-hook {spec!r} cannot be loaded: {e}",
                          reason="bad_option") from None
    if not callable(fn):
        raise IngestError(f"--action-hook {spec!r} is not a function", reason="bad_option")
    return fn


def hook_step(spec: str, fields: Mapping[str, Any], state: np.ndarray,
              timestamp: float | None = None) -> StepAction:
    """The hook's action for one transition; RejectedAction when it drops or fails."""
    try:
        row = load_hook(spec)(fields, state)
    except IngestError:
        raise
    except Exception as e:  # the user's code: its failure drops the step, named
        raise RejectedAction("hook_error", f"--action-hook raised {type(e).__name__}: {e}") \
            from None
    if row is None:
        raise RejectedAction("hook_dropped", "--action-hook returned None for this step")
    try:
        step = schema_step({"left_active": False, "right_active": False, **dict(row)})
    except (KeyError, TypeError, ValueError) as e:
        raise RejectedAction("hook_error", f"--action-hook returned {dict(row)!r}, not a schema "
                             f"action ({type(e).__name__}: {e})") from None
    return StepAction(step.left, step.right, timestamp=timestamp)
