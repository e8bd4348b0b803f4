"""Reader for the authors' rig: `collect_*/tuple_XXX.npz`, one file per control step.

Each tuple holds s_obs and s_next (70, 3) in metres, the commanded targets tgtA/tgtB (NaN if idle)
and links linkA/linkB (-1 if idle), mode, rc, execA/execB and the rope name (docs/findings.md,
'The authors' rig tuples'); other point counts and units are mapped by
`dlo_data/ingest/rope_geometry.py`, another rig's action fields by an --action-hook. Episodes
are the chains where s_next of one tuple equals s_obs of the next. A flagged tuple (rc != 0, a
hand not executed, a target off the table, a NaN state, a duplicate, an unreadable file) is
dropped and reported; dropping it splits its chain, so no episode ever holds a transition that
did not happen.

Optional `t_obs` and `t_next` (seconds, scalars) are the times of the two states; when every
tuple of a chain has both, the episode keeps them as its timestamps (a motion-capture clock
used to become 0, 1, 2, ...). A tuple with only one of them, non-finite times or `t_next` not
after `t_obs` is dropped (`bad_timestamps`); a tuple whose `t_obs` is before the chain's last
time starts a new chain.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.ingest.action_hook import hook_step
from dlo_data.ingest.base import IngestContext, Recording
from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.limits import load_npz, load_npz_names
from dlo_data.ingest.rope_action import ActionLimits, RejectedAction, resolve, rig_step
from dlo_data.ingest.rope_geometry import real_array
from dlo_data.ingest.state_rules import state_message, state_problem
from dlo_data.records import ActionRules, EpisodeRecord

FORMAT = "tuples"
DESCRIPTION = "the rig's tuple_*.npz folders (one per collect_* run)"
PATTERN = "tuple_*.npz"
REQUIRED = ("s_obs", "s_next", "tgtA", "tgtB", "linkA", "linkB")
IDENTITY = (*REQUIRED, "step")  # a repeated command on a resting rope differs in `step`
OPTIONAL = ("execA", "execB", "rc", "mode", "rope", "step", "t_obs", "t_next")
TIMES = ("t_obs", "t_next")
CHAIN_ATOL_M = 1e-6  # s_next and the next s_obs are the same array saved twice


def _natural_key(p: Path) -> tuple[Any, ...]:
    return tuple(int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name))


def detect(src: Path) -> bool:
    return src.is_dir() and next(src.rglob(PATTERN), None) is not None


def discover(src: Path) -> list[Recording]:
    """Every folder holding tuple files is one recording (a collect_* run)."""
    if not src.is_dir():
        raise IngestError("expected a folder of tuple_*.npz files (or of collect_* folders)",
                          file=str(src), reason="unknown_layout")
    folders = sorted({p.parent for p in src.rglob(PATTERN)})
    return [
        Recording(f, FORMAT, str(f.relative_to(src)) if f != src else src.name) for f in folders
    ]


@dataclass
class _Chain:
    states: list[np.ndarray] = field(default_factory=list)
    active: list[np.ndarray] = field(default_factory=list)
    index: list[np.ndarray] = field(default_factory=list)
    delta: list[np.ndarray] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    times: list[float | None] = field(default_factory=list)  # one per state
    rope: str | None = None


def _load(path: Path, hook: bool = False) -> dict[str, Any]:
    """The tuple's arrays; raises IngestError (reason unreadable/too_large/missing_keys).

    Only the members this layout reads are decompressed (all of them for an --action-hook,
    which may read any), each after its declared size is checked.
    """
    required = ("s_obs", "s_next") if hook else REQUIRED
    data = load_npz(path, None if hook else (*REQUIRED, *OPTIONAL))
    missing = [k for k in required if k not in data]
    if missing:
        have = sorted(load_npz_names(path))
        raise IngestError(f"missing keys {', '.join(missing)} (the file has {', '.join(have)})",
                          file=str(path), reason="missing_keys")
    return data


def _scalar(data: dict[str, Any], key: str, default: Any = None) -> Any:
    if key not in data:
        return default
    v = np.asarray(data[key])
    return v.item() if v.ndim == 0 else v


def _fingerprint(data: dict[str, Any]) -> str:
    h = hashlib.blake2b(digest_size=16)
    for k in IDENTITY:
        if k in data:
            a = np.asarray(data[k])
            h.update(k.encode())
            if a.dtype.kind in "biuf":  # the same numbers in another dtype are the same tuple
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
            else:  # strings, complex: hashed as stored (the parsers refuse them later)
                h.update(str(a.dtype).encode() + np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def read(
    recording: Recording, ctx: IngestContext, limits: ActionLimits | None = None
) -> Iterator[EpisodeRecord]:
    limits = limits or ctx.limits
    rules = ctx.rules
    last_bad: tuple[str, np.ndarray] | None = None  # (tuple name, its bad s_next)
    files = sorted(recording.path.glob(PATTERN), key=_natural_key)
    seen: dict[str, str] = {}
    chain = _Chain()
    local_id = 0

    def close() -> Iterator[EpisodeRecord]:
        nonlocal chain, local_id
        if chain.active:
            yield _episode(local_id, chain, recording, ctx)
            local_id += 1
        chain = _Chain()

    for path in files:
        ctx.frames_read += 1
        try:
            data = _load(path, hook=ctx.action_hook is not None)
            raw_obs = real_array(data["s_obs"], "s_obs", file=str(path))
            raw_next = real_array(data["s_next"], "s_next", file=str(path))
            if not (np.all(np.isfinite(raw_obs)) and np.all(np.isfinite(raw_next))):
                which = "s_obs" if not np.all(np.isfinite(raw_obs)) else "s_next"
                raise IngestError(f"{which} has non-finite values; tuple dropped",
                                  file=str(path), reason="nan_state")
            s_obs = ctx.geometry.state(raw_obs, file=str(path))
            s_next = ctx.geometry.state(raw_next, file=str(path))
            times = _times(data, path)
        except IngestError as e:
            ctx.reject(e.kind, e.reason, file=path, frame=None)
            yield from close()
            continue
        bad = _bad_state(path, s_obs, s_next, rules, last_bad)
        if bad is not None:
            (reason, message), last_bad = bad
            ctx.reject(reason, f"{message}; tuple dropped, episode split here", file=path,
                       frame=None)
            yield from close()
            continue
        fp = _fingerprint(data)
        if fp in seen:
            ctx.reject("duplicate", f"duplicates {seen[fp]}; dropped", file=path, frame=None)
            continue  # a duplicate is a second copy of a transition: the chain goes on without it
        seen[fp] = path.name
        rope = _scalar(data, "rope")
        rope = None if rope is None else str(rope)
        try:
            if ctx.action_hook is not None:
                step = hook_step(ctx.action_hook, ctx.geometry.hook_fields(data), s_obs)
            else:
                step = ctx.geometry.step(rig_step(
                    {k: _scalar(data, k) for k in
                     ("tgtA", "tgtB", "linkA", "linkB", "execA", "execB", "rc", "mode")
                     if k in data}), raw_obs)
            active, index, delta = resolve(step, s_obs, limits)
        except (TypeError, ValueError) as e:  # a rig field of the wrong kind ("false", 3.7)
            ctx.reject("bad_action", f"{e}; tuple dropped, episode split here", file=path,
                       frame=None)
            yield from close()
            continue
        except RejectedAction as e:
            ctx.reject(e.reason, f"{e.message}; tuple dropped, episode split here",
                       file=path, frame=None)
            yield from close()
            continue
        last_time = chain.times[-1] if chain.times else None
        continues = (
            chain.states
            and rope == chain.rope
            and np.allclose(chain.states[-1], s_obs, rtol=0.0, atol=CHAIN_ATOL_M)
            and (times is None or last_time is None or times[0] >= last_time)
        )
        if not continues:
            yield from close()
            chain.states.append(s_obs)
            chain.times.append(None if times is None else times[0])
            chain.rope = rope
        chain.active.append(active)
        chain.index.append(index)
        chain.delta.append(delta)
        chain.states.append(s_next)
        chain.times.append(None if times is None else times[1])
        chain.files.append(path.name)
    yield from close()


def _times(data: dict[str, Any], path: Path) -> tuple[float, float] | None:
    """(t_obs, t_next) in seconds, None when the tuple has neither; IngestError otherwise."""
    have = [k for k in TIMES if k in data]
    if not have:
        return None
    if len(have) == 1:
        raise IngestError(f"has {have[0]} but not {'t_next' if have[0] == 't_obs' else 't_obs'}"
                          ": both times or neither", file=str(path), reason="bad_timestamps")
    t = []
    for k in TIMES:
        a = real_array(data[k], k, file=str(path))
        if a.size != 1 or not np.isfinite(a).all():
            raise IngestError(f"{k} must be one finite time in seconds, got {a.tolist()!r}",
                              file=str(path), reason="bad_timestamps")
        t.append(float(a.reshape(())))
    if not t[1] > t[0]:
        raise IngestError(f"t_next ({t[1]!r} s) is not after t_obs ({t[0]!r} s)",
                          file=str(path), reason="bad_timestamps")
    return t[0], t[1]


def _bad_state(
    path: Path, s_obs: np.ndarray, s_next: np.ndarray, rules: ActionRules,
    last_bad: tuple[str, np.ndarray] | None,
) -> tuple[tuple[str, str], tuple[str, np.ndarray] | None] | None:
    """((reason, message), the new last bad s_next) when s_obs or s_next breaks a state rule.

    The message names which state of the tuple is bad; an s_obs that is the s_next rejected
    just before says so, so one bad state reads as one (with the two tuples it ends)."""
    problems = {"s_obs": state_problem(s_obs, rules), "s_next": state_problem(s_next, rules)}
    name = "s_obs" if problems["s_obs"] is not None else "s_next"
    problem = problems[name]
    if problem is None:
        return None
    state = s_obs if name == "s_obs" else s_next
    if (name == "s_obs" and last_bad is not None
            and np.allclose(last_bad[1], state, rtol=0.0, atol=CHAIN_ATOL_M)):
        msg = f"s_obs is {last_bad[0]}'s s_next, rejected there ({problem.rule})"
    else:
        msg = f"{name}: {state_message(problem, state, rules)}"
    return (problem.rule, msg), ((path.name, s_next) if problems["s_next"] is not None
                                 else None)


def _episode(
    local_id: int, chain: _Chain, recording: Recording, ctx: IngestContext
) -> EpisodeRecord:
    return EpisodeRecord.from_actions(
        local_id,
        np.stack(chain.states),
        np.stack(chain.active),
        np.stack(chain.index),
        np.stack(chain.delta),
        source="real",
        rope_id=ctx.rope_id(chain.rope),
        recipe_id=recording.recording_id,
        meta={"recording": recording.recording_id, "format": FORMAT, "tuples": chain.files},
        timestamps=(None if any(t is None for t in chain.times)
                    else np.asarray(chain.times, dtype=np.float64)),
    )
