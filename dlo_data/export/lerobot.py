"""`dlo-data export --format lerobot`: a dataset or release as a LeRobot v3.0 dataset.

Layout (LeRobot's `datasets/utils.py` constants): `meta/info.json`, `meta/stats.json`,
`meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet`,
`data/chunk-CCC/file-FFF.parquet`. One LeRobot frame per dlo-data row: `observation.state` is
the 70 x 3 state flattened (names `s00_x` ... `s69_z`), `action` the 8 numbers of u_t
(per hand: active, index, dx, dy). The last frame of an episode has no action in dlo-data; it is
written as both hands idle (the schema's idle encoding) with `next.done` true.

Timing: LeRobot's `timestamp` must be frame_index / fps with one integer `fps` per dataset
(its loader and `delta_timestamps` assume a fixed rate). dlo-data steps are not at a fixed rate:
a state is recorded when the rope is at rest after an action, so a step lasts a variable settle
time (seconds in sim; robot and perception time for real data), and longer than one frame at the
smallest integer rate (1 fps). So `timestamp` stays frame_index / fps (one frame per step), and
the real step time is written as `dlo.timestamp` (seconds, the dlo-data timestamp), which
`dlo-data ingest` reads back. `dlo.is_real` (bool) tells real episodes from simulated ones,
beside the task string; `dlo.episode_id` keeps the dlo-data episode id. Episodes of a release
are ordered train, validation, test so `info.json` `splits` are episode ranges.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dlo_data.errors import DloDataError
from dlo_data.lerobot_format import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILE_MB,
    DATA_PATH,
    EPISODES_PATH,
    FEATURES,
    INFO_PATH,
    QUANTILES,
    STATS_PATH,
    TASKS_PATH,
)
from dlo_data.store.atomic import publish_dir, write_bytes_atomic
from dlo_data.store.layout import TMP_PREFIX
from dlo_data.store.provenance import ReleaseSource

_ARROW = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(),
          "bool": pa.bool_()}


def _schema() -> pa.Schema:
    fields = []
    for k, f in FEATURES.items():
        t = _ARROW[f["dtype"]]
        fields.append(pa.field(k, pa.list_(t, f["shape"][0]) if f["shape"][0] > 1 else t))
    return pa.schema(fields)


def _task(source: str, rope: str) -> str:
    return f"bimanual pick-lift-move-place of a rope on a table ({source}, rope {rope})"


def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dimension stats of one feature over one episode, as LeRobot computes them."""
    x2 = x.reshape(len(x), -1).astype(np.float64)
    out = {"min": x2.min(0), "max": x2.max(0), "mean": x2.mean(0), "std": x2.std(0),
           "count": np.array([len(x2)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x2, q, axis=0)
    return out


def _aggregate(parts: list[dict[str, np.ndarray]]) -> dict[str, list]:
    """Combine per-episode stats like LeRobot's `aggregate_stats` (exact moments, weighted q)."""
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
    total = counts.sum()
    means = np.stack([p["mean"] for p in parts])
    mean = (means * counts[:, None]).sum(0) / total
    var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)
           * counts[:, None]).sum(0) / total
    out = {"min": np.min([p["min"] for p in parts], 0), "max": np.max([p["max"] for p in parts], 0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)])}
    for q in QUANTILES:
        k = f"q{round(q * 100):02d}"
        out[k] = (np.stack([p[k] for p in parts]) * counts[:, None]).sum(0) / total
    return {k: v.tolist() for k, v in out.items()}


def _order(ds: Any) -> tuple[list[int], dict[str, str]]:
    """Episode ids in export order and LeRobot `splits` ranges ("start:end" of episode index)."""
    p = ds.manifest.provenance
    rel = p.release.raw if isinstance(p, ReleaseSource) and p.release else None
    ids = [int(e) for e in ds.episode_ids]
    if not rel:
        return sorted(ids), {"train": f"0:{len(ids)}"}
    by_split: dict[str, list[int]] = {}
    for by in rel["splits"].values():
        for split, d in by.items():
            by_split.setdefault(split, []).extend(d["episode_ids"])
    order, splits = [], {}
    for split in ("train", "validation", "test"):
        members = sorted(by_split.get(split, []))
        if members:
            splits[split] = f"{len(order)}:{len(order) + len(members)}"
            order += members
    return order, splits


def _tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes it: the task string is the frame's index."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.large_string())})
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _list_column(rows: list[np.ndarray]) -> pa.Array:
    """Equal-length vectors as a `list<double>` (or `list<int64>`) column, built in one go."""
    values = np.stack(rows)
    offsets = np.arange(0, values.size + 1, values.shape[1], dtype=np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values.reshape(-1)))


def _write_episodes(work: Path, rows: list[dict[str, Any]],
                    stats: dict[str, list[dict[str, np.ndarray]]]) -> None:
    """meta/episodes/chunk-CCC/file-FFF.parquet: one row per episode with its stats, files of
    about DATA_FILE_MB each (per-episode stats of 218 numbers x 10 add up at 43,200 episodes)."""
    per_episode = sum(8 * 10 * f["shape"][0] for f in FEATURES.values()) + 200
    per_file = max(1, int(DATA_FILE_MB * 1_000_000 // per_episode))
    for f_index, start in enumerate(range(0, len(rows), per_file)):
        part = rows[start : start + per_file]
        cols: dict[str, Any] = {k: [r[k] for r in part] for k in part[0]}
        for k in FEATURES:
            for name in stats[k][0]:
                vecs = [stats[k][i][name] for i in range(start, start + len(part))]
                col = _list_column(vecs)
                if name == "count":
                    col = col.cast(pa.list_(pa.int64()))
                cols[f"stats/{k}/{name}"] = col
        cols["meta/episodes/chunk_index"] = [f_index // CHUNKS_SIZE] * len(part)
        cols["meta/episodes/file_index"] = [f_index % CHUNKS_SIZE] * len(part)
        table = pa.table(cols)
        _write_parquet(table, work / EPISODES_PATH.format(chunk_index=f_index // CHUNKS_SIZE,
                                                          file_index=f_index % CHUNKS_SIZE))


def _write_parquet(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{TMP_PREFIX}{os.getpid()}-{path.name}")
    pq.write_table(table, tmp, compression="snappy")
    tmp.replace(path)


def export_lerobot(src: str | Path, out: str | Path, *, fps: int = 1,
                   overwrite: bool = False) -> dict[str, Any]:
    """Write the dataset (or release) at `src` as a LeRobot v3.0 dataset at `out`."""
    from dlo_data.opener import open_dataset

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise DloDataError("output folder exists and is not empty (pass --overwrite)",
                               file=str(out))
        if not (out / INFO_PATH).is_file():  # --overwrite deletes: only an earlier export
            raise DloDataError("--overwrite replaces only an earlier LeRobot export (with "
                               f"{INFO_PATH}); choose another output folder", file=str(out))
    if fps < 1:
        raise DloDataError(f"--fps must be a positive integer, not {fps}")
    ds = open_dataset(src)
    order, splits = _order(ds)
    work = out.with_name(f"{TMP_PREFIX}{os.getpid()}-{out.name}")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    schema = _schema()
    tasks: dict[str, int] = {}
    ep_rows: list[dict[str, Any]] = []
    ep_stats: dict[str, list[dict[str, np.ndarray]]] = {k: [] for k in FEATURES}
    pending: list[pa.Table] = []
    pending_bytes, file_index, index = 0, 0, 0
    limit = DATA_FILE_MB * 1_000_000

    def flush() -> None:
        nonlocal pending, pending_bytes, file_index
        if pending:
            path = work / DATA_PATH.format(chunk_index=file_index // CHUNKS_SIZE,
                                           file_index=file_index % CHUNKS_SIZE)
            _write_parquet(pa.concat_tables(pending), path)
            pending, pending_bytes, file_index = [], 0, file_index + 1

    try:
        for ep_index, eid in enumerate(order):
            ep = ds.episode(eid, diagnostics=False)
            n = ep.states.shape[0]
            task = _task(ep.source, ep.rope_id)
            task_index = tasks.setdefault(task, len(tasks))
            action = np.zeros((n, 8), dtype=np.float32)
            for h in range(2):
                action[:-1, 4 * h] = ep.active[:, h]
                action[:-1, 4 * h + 1] = ep.index[:, h]
                action[:-1, 4 * h + 2 : 4 * h + 4] = ep.delta[:, h]
            frame = np.arange(n, dtype=np.int64)
            cols = {
                "observation.state": np.asarray(ep.states, dtype=np.float32).reshape(n, 210),
                "action": action,
                "next.done": frame == n - 1,
                "dlo.episode_id": np.full(n, eid, dtype=np.int64),
                "dlo.timestamp": np.asarray(ep.timestamps, dtype=np.float64),
                "dlo.is_real": np.full(n, ep.source == "real", dtype=bool),
                "timestamp": (frame / fps).astype(np.float32),
                "frame_index": frame,
                "episode_index": np.full(n, ep_index, dtype=np.int64),
                "index": np.arange(index, index + n, dtype=np.int64),
                "task_index": np.full(n, task_index, dtype=np.int64),
            }
            arrays = []
            for f in schema:
                v = cols[f.name]
                if pa.types.is_fixed_size_list(f.type):
                    arrays.append(pa.FixedSizeListArray.from_arrays(
                        pa.array(v.reshape(-1)), f.type.list_size))
                else:
                    arrays.append(pa.array(v, type=f.type))
            table = pa.Table.from_arrays(arrays, schema=schema)
            if pending and pending_bytes + table.nbytes > limit:
                flush()
            for k, v in cols.items():
                ep_stats[k].append(_stats(np.asarray(v, dtype=np.float64)))
            ep_rows.append({"episode_index": ep_index, "tasks": [task], "length": n,
                            "data/chunk_index": file_index // CHUNKS_SIZE,
                            "data/file_index": file_index % CHUNKS_SIZE,
                            "dataset_from_index": index, "dataset_to_index": index + n})
            pending.append(table)
            pending_bytes += table.nbytes
            index += n
        flush()
        if not ep_rows:
            raise DloDataError("dataset has no episodes to export", file=str(src))
        _write_episodes(work, ep_rows, ep_stats)
        _write_parquet(_tasks_table(list(tasks)), work / TASKS_PATH)
        stats = {k: _aggregate(v) for k, v in ep_stats.items()}
        write_bytes_atomic(work / STATS_PATH, json.dumps(stats, indent=1).encode())
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": "bimanual_rope_dlo_data",
            "total_episodes": len(ep_rows), "total_frames": index, "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": 200, "fps": fps, "splits": splits,
            "data_path": DATA_PATH, "video_path": None, "features": FEATURES,
        }
        write_bytes_atomic(work / INFO_PATH, json.dumps(info, indent=4).encode())
        publish_dir(work, out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return info
