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
the real step time is written as `dlo.timestamp` (seconds, the dlo-data timestamp, float64 in
the Parquet files), which `dlo-data ingest` reads back, and as `dlo.timestamp_ns` (int64
nanoseconds): LeRobot 0.7.1 hands float64 scalars out as float32 (absolute Unix times all read
1766390400.0), int64 exactly, so `item["dlo.timestamp_ns"] / 1e9` is the full-precision time.
The same clock float32-safe: `dlo.episode_time` (float32 seconds since the episode's first
state) and `dlo.episode_start_ns` (int64, that first state's time).
Units, shapes and frames ride in the data files' Parquet field metadata (`FIELD_FACTS`).
`dlo.is_real` (bool) tells real episodes from simulated ones,
beside the task string; `dlo.episode_id` keeps the dlo-data episode id. Episodes of a release
are ordered train, validation, test so `info.json` `splits` are episode ranges.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dlo_data.errors import DloDataError
from dlo_data.export.lerobot_stats import STAT_NAMES, DatasetStats, episode_stats
from dlo_data.lerobot_format import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILE_MB,
    DATA_PATH,
    EPISODE_START_NS,
    EPISODE_TIME,
    EPISODES_PATH,
    FEATURES,
    FIELD_FACTS,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    TIMESTAMP_NS,
)
from dlo_data.schema import FIELDS_KEY
from dlo_data.store.atomic import work_dir_for, write_bytes_atomic
from dlo_data.store.oserrors import one_line_os_errors
from dlo_data.store.plain_parquet import RollingParquetFiles, write_plain_parquet
from dlo_data.store.provenance import ReleaseSource
from dlo_data.store.publish import claim_output, publish_folder
from dlo_data.store.sources import LocalShards

ROW_GROUP_ROWS = 16_384  # rows per block / row group: ~15 MB of frames, bounded memory
_ARROW = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(),
          "bool": pa.bool_()}


def to_nanoseconds(seconds: np.ndarray) -> np.ndarray:
    """float64 seconds as int64 nanoseconds, rounded from the exact value of each float
    (whole seconds and the fraction apart: `t * 1e9` alone rounds 1.77e18 to 256 ns)."""
    t = np.asarray(seconds, dtype=np.float64)
    whole = np.floor(t)
    return whole.astype(np.int64) * 1_000_000_000 + np.rint((t - whole) * 1e9).astype(np.int64)


def _schema() -> pa.Schema:
    """The data files' schema: LeRobot's features, each with its `FIELD_FACTS` as field
    metadata and all of them as the file key `dlo_data.fields` (what duckdb and polars show)."""
    fields = []
    for k, f in FEATURES.items():
        t = _ARROW[f["dtype"]]
        facts = FIELD_FACTS.get(k, {})
        meta = {m: json.dumps(v) if isinstance(v, list) else str(v) for m, v in facts.items()}
        fields.append(pa.field(k, pa.list_(t, f["shape"][0]) if f["shape"][0] > 1 else t,
                               metadata=meta or None))
    doc = json.dumps(FIELD_FACTS, separators=(",", ":")).encode()
    return pa.schema(fields, metadata={FIELDS_KEY.encode(): doc})


def _task(source: str, rope: str) -> str:
    return f"bimanual pick-lift-move-place of a rope on a table ({source}, rope {rope})"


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


def _list_column(values: np.ndarray) -> pa.Array:
    """(rows, dims) as a `list<double>` (or `list<int64>`) column, built in one go."""
    offsets = np.arange(0, values.size + 1, values.shape[1], dtype=np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values.reshape(-1)))


def _episode_nbytes(schema: pa.Schema, n: int) -> int:
    """Arrow bytes of an episode's n rows (`pa.Table.nbytes` of them alone): what the data
    files are cut by, so a file holds about DATA_FILE_MB of rows."""
    total = 0
    for f in schema:
        t, size = f.type, 1
        if pa.types.is_fixed_size_list(t):
            t, size = t.value_type, t.list_size
        total += (n * size + 7) // 8 if pa.types.is_boolean(t) else n * size * t.bit_width // 8
    return total


class _RollingParquet:
    """LeRobot's files of one path pattern (data or episode files), by file index, written
    through the store's `RollingParquetFiles` one row group at a time."""

    def __init__(self, work: Path, pattern: str) -> None:
        self.work, self.pattern = work, pattern
        self.files = RollingParquetFiles(compression="snappy")

    @property
    def paths(self) -> list[Path]:
        return self.files.paths

    def write(self, table: pa.Table, index: int) -> None:
        self.files.write(table, self.work / self.pattern.format(
            chunk_index=index // CHUNKS_SIZE, file_index=index % CHUNKS_SIZE))

    def close(self) -> None:
        self.files.close()

    def abort(self) -> None:
        self.files.abort()


def _runs(keys: np.ndarray) -> list[tuple[int, int, int]]:
    """(key, start, stop) of each run of equal consecutive keys."""
    cut = np.flatnonzero(np.diff(keys)) + 1
    starts = np.concatenate([[0], cut])
    stops = np.concatenate([cut, [len(keys)]])
    return [(int(keys[a]), int(a), int(b)) for a, b in zip(starts, stops)]


class _Block:
    """Consecutive episodes in export order, gathered until about ROW_GROUP_ROWS rows: the
    unit of work (one row group of a data file, one pass of the per-episode statistics)."""

    def __init__(self) -> None:
        self.states: list[np.ndarray] = []
        self.active: list[np.ndarray] = []
        self.index: list[np.ndarray] = []
        self.delta: list[np.ndarray] = []
        self.timestamps: list[np.ndarray] = []
        self.eids: list[int] = []
        self.tasks: list[int] = []
        self.task_names: list[str] = []
        self.is_real: list[bool] = []
        self.lengths: list[int] = []
        self.rows = 0

    def add(self, ep: Any, task_index: int, task: str) -> None:
        n = int(ep.states.shape[0])
        self.states.append(ep.states)
        self.active.append(ep.active)
        self.index.append(ep.index)
        self.delta.append(ep.delta)
        self.timestamps.append(ep.timestamps)
        self.eids.append(int(ep.episode_id))
        self.tasks.append(task_index)
        self.task_names.append(task)
        self.is_real.append(ep.source == "real")
        self.lengths.append(n)
        self.rows += n

    def columns(self, first_episode: int, first_row: int, fps: int) -> dict[str, np.ndarray]:
        """The block's frames, one array per LeRobot feature (the last frame of an episode:
        both hands idle, `next.done` true)."""
        lens = np.asarray(self.lengths, dtype=np.int64)
        rows = int(lens.sum())
        starts = np.cumsum(lens) - lens
        frame = np.arange(rows, dtype=np.int64) - np.repeat(starts, lens)
        last = frame == np.repeat(lens - 1, lens)
        moved = np.flatnonzero(~last)  # rows with an action: all but each episode's last
        active = np.concatenate(self.active).reshape(-1, 2)
        index = np.concatenate(self.index).reshape(-1, 2)
        delta = np.concatenate(self.delta).reshape(-1, 2, 2)
        action = np.zeros((rows, 8), dtype=np.float32)
        for h in range(2):
            action[moved, 4 * h] = active[:, h]
            action[moved, 4 * h + 1] = index[:, h]
            action[moved, 4 * h + 2 : 4 * h + 4] = delta[:, h]
        times = np.concatenate(self.timestamps).astype(np.float64, copy=False)
        first = np.repeat(times[starts], lens)
        return {
            "observation.state": np.concatenate(self.states).astype(np.float32, copy=False)
            .reshape(rows, 210),
            "action": action,
            "next.done": last,
            "dlo.episode_id": np.repeat(np.asarray(self.eids, dtype=np.int64), lens),
            "dlo.timestamp": times,
            TIMESTAMP_NS: to_nanoseconds(times),
            EPISODE_TIME: (times - first).astype(np.float32),
            EPISODE_START_NS: to_nanoseconds(first),
            "dlo.is_real": np.repeat(np.asarray(self.is_real, dtype=bool), lens),
            "timestamp": (frame / fps).astype(np.float32),
            "frame_index": frame,
            "episode_index": np.repeat(
                np.arange(first_episode, first_episode + len(lens), dtype=np.int64), lens),
            "index": np.arange(first_row, first_row + rows, dtype=np.int64),
            "task_index": np.repeat(np.asarray(self.tasks, dtype=np.int64), lens),
        }


def _data_table(schema: pa.Schema, cols: dict[str, np.ndarray]) -> pa.Table:
    arrays = []
    for f in schema:
        v = cols[f.name]
        if pa.types.is_fixed_size_list(f.type):
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)),
                                                            f.type.list_size))
        else:
            arrays.append(pa.array(v, type=f.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def _episodes_table(first_episode: int, first_row: int, block: _Block, data_file: np.ndarray,
                    meta_file: np.ndarray,
                    stats: dict[str, dict[str, np.ndarray]]) -> pa.Table:
    """meta/episodes rows of a block: one per episode, its place in the data files and its
    per-episode stats (columns in LeRobot's order: episode fields, stats, own file)."""
    lens = np.asarray(block.lengths, dtype=np.int64)
    to = first_row + np.cumsum(lens)
    cols: dict[str, pa.Array] = {
        "episode_index": pa.array(np.arange(first_episode, first_episode + len(lens))),
        "tasks": pa.array([[t] for t in block.task_names], pa.list_(pa.string())),
        "length": pa.array(lens),
        "data/chunk_index": pa.array(data_file // CHUNKS_SIZE),
        "data/file_index": pa.array(data_file % CHUNKS_SIZE),
        "dataset_from_index": pa.array(to - lens),
        "dataset_to_index": pa.array(to),
    }
    for k in FEATURES:
        for name in STAT_NAMES:
            cols[f"stats/{k}/{name}"] = _list_column(stats[k][name])
    cols["meta/episodes/chunk_index"] = pa.array(meta_file // CHUNKS_SIZE)
    cols["meta/episodes/file_index"] = pa.array(meta_file % CHUNKS_SIZE)
    return pa.table(cols)


def _keep_one_shard(ds: Any, order: list[int]) -> None:
    """When the export order visits every shard in one run (a dataset: ids sorted in shard
    order), a decoded shard is never needed again once the next starts: have the reader keep
    only the shard in use, not its default budget, so memory stays flat in the dataset's size.
    A release's split mixes its sim and real shards in id order; there the reader's bounded
    budget stays, or every switch would decode a shard again."""
    if not isinstance(ds.source, LocalShards):
        return
    idx = ds.manifest.episodes
    shard_of = dict(zip((int(e) for e in idx.id), (int(s) for s in idx.shard)))
    seq = [shard_of[e] for e in order]
    runs = 1 + sum(a != b for a, b in zip(seq, seq[1:])) if seq else 0
    if runs == len(set(seq)):
        ds.source.shards.max_bytes = 0


def export_lerobot(src: str | Path, out: str | Path, *, fps: int = 1,
                   overwrite: bool = False) -> dict[str, Any]:
    """Write the dataset (or release) at `src` as a LeRobot v3.0 dataset at `out`.

    Streams: episodes are read in export order and handled a block at a time (about
    ROW_GROUP_ROWS rows: one row group of a data file, one vectorised pass of the per-episode
    statistics, one row group of the episode files); only running sums outlive a block.
    """
    from dlo_data.opener import open_dataset

    out = Path(out)
    if fps < 1:
        raise DloDataError(f"--fps must be a positive integer, not {fps}")
    with one_line_os_errors(file=out), claim_output(out):
        _check_output(out, overwrite)
        ds = open_dataset(src)
        needed = sum(s.parquet.bytes for s in ds.manifest.shards)
        with one_line_os_errors(file=out, needed_bytes=needed):
            return _export(ds, src, out, fps)


def _check_output(out: Path, overwrite: bool) -> None:
    """May the export be written to `out`? Checked under the output lock (`claim_output`)."""
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise DloDataError("output folder exists and is not empty; choose a new folder"
                               + (" or pass --overwrite to replace this earlier export"
                                  if (out / INFO_PATH).is_file() else ""), file=str(out))
        if not (out / INFO_PATH).is_file():  # --overwrite replaces: only an earlier export
            raise DloDataError("--overwrite replaces only an earlier LeRobot export (with "
                               f"{INFO_PATH}); choose another output folder", file=str(out))


def _export(ds: Any, src: str | Path, out: Path, fps: int) -> dict[str, Any]:
    order, splits = _order(ds)
    _keep_one_shard(ds, order)
    work = work_dir_for(out)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    schema = _schema()
    data_files = _RollingParquet(work, DATA_PATH)
    episode_files = _RollingParquet(work, EPISODES_PATH)
    per_episode = sum(8 * 10 * f["shape"][0] for f in FEATURES.values()) + 200
    per_meta_file = max(1, int(DATA_FILE_MB * 1_000_000 // per_episode))
    limit = DATA_FILE_MB * 1_000_000
    totals = {k: DatasetStats() for k in FEATURES}
    tasks: dict[str, int] = {}
    n_episodes = n_rows = 0
    file_index, file_bytes = 0, 0

    def flush(block: _Block) -> None:
        nonlocal n_episodes, n_rows, file_index, file_bytes
        lens = block.lengths
        data_file = np.empty(len(lens), dtype=np.int64)
        for i, n in enumerate(lens):  # a new file when this episode would pass the limit
            nbytes = _episode_nbytes(schema, n)
            if file_bytes and file_bytes + nbytes > limit:
                file_index, file_bytes = file_index + 1, 0
            data_file[i] = file_index
            file_bytes += nbytes
        cols = block.columns(n_episodes, n_rows, fps)
        table = _data_table(schema, cols)
        row_of = np.concatenate([[0], np.cumsum(lens)])
        for f_index, a, b in _runs(data_file):
            data_files.write(table.slice(row_of[a], row_of[b] - row_of[a]), f_index)
        del table
        stats = {k: episode_stats(v, np.asarray(lens)) for k, v in cols.items()}
        del cols
        for k, s in stats.items():
            totals[k].add(s)
        meta_file = np.arange(n_episodes, n_episodes + len(lens)) // per_meta_file
        eps = _episodes_table(n_episodes, n_rows, block, data_file, meta_file, stats)
        for f_index, a, b in _runs(meta_file):
            episode_files.write(eps.slice(a, b - a), f_index)
        n_episodes += len(lens)
        n_rows += block.rows

    try:
        block = _Block()
        for eid in order:
            ep = ds.episode(eid, diagnostics=False)
            task = _task(ep.source, ep.rope_id)
            block.add(ep, tasks.setdefault(task, len(tasks)), task)
            if block.rows >= ROW_GROUP_ROWS:
                flush(block)
                block = _Block()
        if block.lengths:
            flush(block)
        data_files.close()
        episode_files.close()
        if not n_episodes:
            raise DloDataError("dataset has no episodes to export", file=str(src))
        _variance_pass(episode_files.paths, totals)
        write_plain_parquet(_tasks_table(list(tasks)), work / TASKS_PATH)
        stats = {k: v.result() for k, v in totals.items()}
        write_bytes_atomic(work / STATS_PATH, json.dumps(stats, indent=1).encode())
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": "bimanual_rope_dlo_data",
            "total_episodes": n_episodes, "total_frames": n_rows, "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": 200, "fps": fps, "splits": splits,
            "data_path": DATA_PATH, "video_path": None, "features": FEATURES,
        }
        write_bytes_atomic(work / INFO_PATH, json.dumps(info, indent=4).encode())
        publish_folder(work, out)
    except BaseException:
        data_files.abort()
        episode_files.abort()
        shutil.rmtree(work, ignore_errors=True)
        raise
    return info


def _variance_pass(paths: list[Path], totals: dict[str, DatasetStats]) -> None:
    """The dataset std needs the dataset mean, known only now: read the per-episode means,
    stds and counts back from the episode files just written, one file at a time."""
    for path in paths:
        names = [f"stats/{k}/{s}" for k in totals for s in ("mean", "std", "count")]
        table = pq.read_table(path, columns=names)
        for k, agg in totals.items():
            mean, std, count = (_matrix(table.column(f"stats/{k}/{s}"))
                                for s in ("mean", "std", "count"))
            agg.add_variance(mean, std, count)


def _matrix(col: pa.ChunkedArray) -> np.ndarray:
    """A list column of equal-length vectors as (rows, dims)."""
    arr = col.combine_chunks()
    return np.asarray(arr.flatten()).reshape(len(arr), -1)
