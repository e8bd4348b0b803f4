"""Reader for state arrays: one file per recording holding (T+1, N, 3) states and the actions.

Other labs' simulators and motion capture save a whole trajectory as arrays, not one file per
step: a 70-link MuJoCo rope as `states` (N, 70, 3) plus `actions`, markers as (500, 13, 3). Each
needed a 12-19 line converter into `tuples`; `--format states` reads the file as it is:
```
file.npz / file.npy / file.h5 / file.hdf5   (a folder: every such file is one recording)
  states       (T+1, N, 3) positions (key: --states-key / rope-profile key states_key); an
               .npy file is the states array alone (its actions then come from a hook)
  actions in the schema's form (keys fixed):
    active     (T, 2) bool or 0/1 (left, right)
    index      (T, 2) whole numbers: grasped point, in the recorded points
    delta      (T, 2, 2) in-plane move, recording units   or
    target     (T, 2, 3) commanded target position, recording units (NaN when idle)
  or any other action array (key: --actions-key, default `actions`), (T, ...) or (T+1, ...)
               rows, mapped by an --action-hook: the hook gets {"action": row k, "step": k,
               "time": t_k or None, "<states>_next": the recorded state after the step, and
               row k of every other numeric array with T or T+1 rows}, in recording units
  timestamps   optional (T+1,) seconds (key: --timestamps-key)
  rows         a (T+1, C) array of flat rows (Obi: length, feature points, poses, ...) as the
               states array: `--states-columns START:STOP` (key states_columns) names the
               columns of the points, x y z each; the hook gets them as `<states>` (metres)
               and the whole row as `<states>_row` (as recorded), and as `action` when
               --actions-key names the same array
```
Units, `--z-offset` and `--resample` apply as for every layout (`rope_geometry`), the action
bounds and state rules too: a bad state or step is dropped and splits the episode, named by the
file, key and row. An action array with T+1 rows (one per state, as simulators log it) has its
last row ignored: it leads to no recorded state. Not auto-detected (an .npz or .hdf5 could be
another layout): pass `--format states`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.errors import MissingDependencyError
from dlo_data.ingest.aloha_hdf5 import check_real, flag_array, index_array
from dlo_data.ingest.base import IngestContext, Recording
from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.frames import Frame, check_counts, episodes_from_frames
from dlo_data.ingest.limits import MAX_ARRAY_BYTES, check_dataset, check_regular, load_npz
from dlo_data.ingest.rope_action import IDLE, HandCommand, StepAction, rig_hand
from dlo_data.records import EpisodeRecord

FORMAT = "states"
DESCRIPTION = "files of state arrays (T+1, N, 3) with actions (.npz, .npy, .h5, .hdf5)"
SUFFIXES = (".npz", ".npy", ".h5", ".hdf5")
SCHEMA_KEYS = ("active", "index", "delta", "target")


def detect(src: Path) -> bool:
    """Never guessed: an .npz or .hdf5 may as well be tuples or ALOHA; --format states."""
    return False


def discover(src: Path) -> list[Recording]:
    if src.is_file():
        if src.suffix.lower() not in SUFFIXES:
            raise IngestError(f"--format states reads {', '.join(SUFFIXES)} files, not "
                              f"{src.suffix or 'a file without a suffix'}", file=str(src),
                              reason="unreadable")
        return [Recording(src, FORMAT, src.name)]
    files = sorted(p for p in src.rglob("*") if p.suffix.lower() in SUFFIXES)
    return [Recording(p, FORMAT, str(p.relative_to(src))) for p in files]


def _load(path: Path, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The arrays of the file, each size-checked before it is read."""
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return load_npz(path, None, max_bytes=MAX_ARRAY_BYTES)
    if suffix == ".npy":
        from dlo_data.ingest.limits import open_regular

        with open_regular(path, max_bytes=MAX_ARRAY_BYTES) as f:
            try:
                return {wanted[0]: np.load(f, allow_pickle=False)}
            except (ValueError, OSError, EOFError) as e:
                raise IngestError(f"cannot read npy: {e}", file=str(path),
                                  reason="unreadable") from None
    try:
        import h5py
    except ImportError:
        raise MissingDependencyError("reading HDF5 needs h5py: pip install 'dlo-data[ingest]'") \
            from None
    check_regular(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise IngestError(f"cannot open HDF5 file: {e}", file=str(path),
                          reason="unreadable") from None
    out: dict[str, np.ndarray] = {}
    with f:
        names: list[str] = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        for name in names:
            ds = f[name]
            check_dataset(ds, f"/{name}", file=str(path))  # whole: every array is read whole
            out[name] = np.asarray(ds[()])
    return out


def read(recording: Recording, ctx: IngestContext) -> Iterator[EpisodeRecord]:
    path = recording.path
    p = ctx.profile
    data = _load(path, (p.states_key,))
    if p.states_key not in data:
        raise IngestError(f"no {p.states_key!r} array (the file has {', '.join(sorted(data))}): "
                          "name the states with --states-key", file=str(path),
                          reason="missing_keys")
    check_real(data[p.states_key], p.states_key, path)
    data = _points_of_rows(data, p.states_key, p.columns(), path)
    states = data[p.states_key]
    if states.ndim != 3 or states.shape[2] != 3 or states.shape[0] < 2:
        rows = (f"; rows of {states.shape[1]} numbers: name the point columns with the "
                "rope-profile key states_columns (option --states-columns START:STOP)"
                if states.ndim == 2 else "")
        raise IngestError(f"{p.states_key} has shape {states.shape}, expected (T+1, N, 3) with "
                          f"T >= 1{rows}", file=str(path), reason="bad_shape")
    n = states.shape[0]
    times = None
    if p.timestamps_key in data:
        ts = data[p.timestamps_key]
        check_real(ts, p.timestamps_key, path)
        if ts.shape != (n,):
            raise IngestError(f"{p.timestamps_key} has shape {ts.shape}, expected ({n},): one "
                              "time per state", file=str(path), reason="count_mismatch")
        times = ts.astype(np.float64)
    where = f"{path}:{p.actions_key if ctx.action_hook else 'active/index'}"
    actions = (_hook_rows(data, n, times, p.states_key, p.actions_key) if ctx.action_hook
               else _schema(data, n, path))
    check_counts(n, len(actions), file=str(path), actions_file=where)
    frames = (Frame(index=k, file=f"{path}:{p.states_key}", state=states[k],
                    timestamp=None if times is None else float(times[k])) for k in range(n))
    yield from episodes_from_frames(frames, actions, camera=None, recording=recording, ctx=ctx,
                                    actions_file=where, meta={"states_key": p.states_key})


def _points_of_rows(data: dict[str, np.ndarray], key: str, cols: slice | None,
                    path: Path) -> dict[str, np.ndarray]:
    """With `states_columns`, the states array's rows (T+1, C) become their points (T+1, K, 3).

    Simulators such as Obi log one flat row per step (length, feature points, end-effector
    poses, ...). The hook keeps the whole row: under the actions key when it names the same
    array, and as `<states>_row` (as recorded, no unit conversion)."""
    if cols is None:
        return data
    rows = data[key]
    if rows.ndim != 2 or rows.shape[1] < cols.stop:
        raise IngestError(f"{key} has shape {rows.shape}: states_columns {cols.start}:{cols.stop} "
                          f"needs rows (T+1, C) of at least {cols.stop} columns",
                          file=str(path), reason="bad_shape")
    out = dict(data)
    out[key] = rows[:, cols].reshape(rows.shape[0], -1, 3)
    out[f"{key}_row"] = rows
    return out


def _rows(a: np.ndarray, n: int, what: str, path: Path) -> np.ndarray:
    """T rows of an action array with T or T+1 rows (the last of T+1 leads nowhere)."""
    if a.ndim == 0 or a.shape[0] not in (n - 1, n):
        raise IngestError(f"{what} has {a.shape[0] if a.ndim else 0} rows for {n} states: "
                          f"expected {n - 1} (one per transition) or {n} (one per state)",
                          file=str(path), reason="count_mismatch")
    return a[: n - 1]


def _schema(data: Mapping[str, np.ndarray], n: int, path: Path) -> list[StepAction]:
    """Steps from active/index and delta or target arrays, parsed strictly."""
    if "active" not in data or "index" not in data or not (
            "delta" in data or "target" in data):
        have = ", ".join(sorted(data))
        raise IngestError(
            "no rope action: give active (T, 2), index (T, 2) and delta (T, 2, 2) or target "
            f"(T, 2, 3), or map the file's own action array with --action-hook (the file has "
            f"{have})", file=str(path), reason="no_rope_action")
    active = flag_array(_rows(data["active"], n, "active", path), "active", path)
    index = index_array(_rows(data["index"], n, "index", path), active, "index", path)
    key = "delta" if "delta" in data else "target"
    check_real(data[key], key, path)
    moves = _rows(data[key], n, key, path).astype(np.float64)
    want = (2, 2) if key == "delta" else (2, 3)
    if active.shape[1:] != (2,) or index.shape != active.shape or moves.shape[1:] != want:
        raise IngestError(f"active {active.shape}, index {index.shape}, {key} {moves.shape}: "
                          f"expected (T, 2), (T, 2), (T, {', '.join(map(str, want))})",
                          file=str(path), reason="bad_shape")
    steps = []
    for k in range(len(active)):
        hands: list[HandCommand] = []
        problem: tuple[str, str] | None = None
        for h in range(2):
            if key == "target":
                cmd, flag = rig_hand(moves[k, h] if active[k, h] else None,
                                     int(index[k, h]) if active[k, h] else -1)
                problem = problem or flag
            else:
                cmd = HandCommand(True, int(index[k, h]), (float(moves[k, h, 0]),
                                                           float(moves[k, h, 1]))) \
                    if active[k, h] else IDLE
            hands.append(cmd)
        steps.append(StepAction(hands[0], hands[1], problem=problem))
    return steps


def _hook_rows(data: Mapping[str, np.ndarray], n: int, times: np.ndarray | None,
               states_key: str, actions_key: str) -> list[StepAction]:
    """One raw row per transition for --action-hook: the action row, step, time and row k of
    every other array with T or T+1 rows."""
    per_step = {k: v for k, v in data.items()
                if v.ndim >= 1 and v.shape[0] in (n - 1, n) and v.dtype.kind in "biuf"}
    steps = []
    for k in range(n - 1):
        fields: dict[str, Any] = {name: v[k] for name, v in per_step.items()}
        fields[f"{states_key}_next"] = data[states_key][k + 1]
        source = f"{states_key}_row" if actions_key == states_key else actions_key
        if source in per_step:
            fields["action"] = per_step[source][k]
        fields["step"] = k
        fields["time"] = None if times is None else float(times[k])
        steps.append(StepAction(IDLE, IDLE, raw=fields))
    return steps
