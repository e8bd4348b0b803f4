"""One release shard, made from its episodes' stored rows with Arrow operations.

A unit of work for `release --jobs` (`dlo_data.jobs.ordered_map`): everything a shard needs
travels in its `ShardTask` (input files, rows, new ids, where its episodes sit on the MCAP
clock), so a shard is the same bytes whichever process writes it and in whatever order.
Rows are taken as slices of the input row groups (each group's CRC-32 checked before it is
decoded), renumbered and filled (`rows.release_table`) on whole columns, never row by row;
statistics come from one pass over the shard (`dlo_data.shard_checks.stats_of_rows`).

`check_input_shard` is the other unit: an input shard's files against the sha256 its manifest
records (a release seals data), with the durations of its episodes for the MCAP timeline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from dlo_data.errors import DatasetCorruptError
from dlo_data.records import EpisodeRecord
from dlo_data.release.rows import release_table
from dlo_data.schema import current_schema
from dlo_data.store.manifest import ShardEntry
from dlo_data.store.statistics import StatsAccumulator


@dataclass
class InputShard:
    """One shard file pair of an input dataset, as its manifest records it."""

    parquet: str  # absolute paths
    parquet_sha256: str
    footer_crc32: int | None
    mcap: str | None = None
    mcap_sha256: str | None = None


def check_input_shard(shard: InputShard, rows: Sequence[tuple[int, int]]) -> np.ndarray:
    """Hash the shard's files against the manifest; return, for each (first row, rows) of
    `rows`, the episode's duration in seconds (last minus first timestamp)."""
    from dlo_data.store.atomic import sha256_file
    from dlo_data.store.parquet_shard import read_row_groups

    for path, want in ((shard.parquet, shard.parquet_sha256), (shard.mcap, shard.mcap_sha256)):
        if path is not None and sha256_file(Path(path)) != want:
            raise DatasetCorruptError("sha256 differs from the manifest (corrupted)", file=path)
    if not rows:
        return np.zeros(0)
    groups = read_row_groups(Path(shard.parquet), ["timestamp"], footer_crc32=shard.footer_crc32)
    ts = np.concatenate([g.column("timestamp").to_numpy(zero_copy_only=False) for g in groups])
    ts = np.nan_to_num(ts, nan=0.0)  # a null stamp reads as 0, as the reader's records do
    first = np.asarray([r for r, _ in rows], dtype=np.int64)
    last = first + np.asarray([n for _, n in rows], dtype=np.int64) - 1
    if len(ts) == 0 or last.max() >= len(ts):
        raise DatasetCorruptError(f"the episode index names rows beyond the shard's {len(ts)}",
                                  file=shard.parquet)
    return ts[last] - ts[first]


@dataclass
class ShardTask:
    """Everything one release shard is made of."""

    root: str  # the release's work folder
    shard_id: int
    parquet_path: str  # relative to root
    mcap_path: str | None
    metadata: dict[str, str]
    inputs: list[InputShard]  # the input shards its episodes come from
    src: np.ndarray  # per episode: index into `inputs`
    row: np.ndarray  # per episode: first row in that input shard
    rows: np.ndarray  # per episode: row count
    orig_id: np.ndarray  # per episode: id in its input
    new_id: np.ndarray  # per episode: id in the release
    mcap_start_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per episode


@dataclass
class ShardDone:
    entry: ShardEntry
    stats: StatsAccumulator
    num_bytes: int  # Arrow size of the rows (the card's `num_bytes`)


def _gather(task: ShardTask) -> pa.Table:
    """The stored rows of the task's episodes, in order, in the current schema's columns."""
    from dlo_data.store.row_groups import RowGroupCache

    cache: RowGroupCache[pa.Table] = RowGroupCache(lambda t, _first: t, keep=4)
    parts: list[pa.Table] = []
    run: list[pa.Table] = []
    run_src = -1
    for k in range(len(task.src)):
        s = int(task.src[k])
        if s != run_src and run:  # one input file's consecutive episodes share a schema
            parts.append(_conform(pa.concat_tables(run)))
            run = []
        run_src = s
        path = Path(task.inputs[s].parquet)  # its footer was checked when the input was opened
        run.append(cache.rows(path, int(task.row[k]), int(task.rows[k])))
    if run:
        parts.append(_conform(pa.concat_tables(run)))
    table = pa.concat_tables(parts).combine_chunks()
    want = np.repeat(task.orig_id, task.rows)
    got = table.column("episode_id").to_numpy()
    if not np.array_equal(got, want):
        k = int(np.flatnonzero(np.repeat(np.arange(len(task.rows)), task.rows)[got != want])[0])
        raise DatasetCorruptError("rows named by the episode index hold another episode",
                                  file=task.inputs[int(task.src[k])].parquet,
                                  episode=int(task.orig_id[k]))
    return table


def _conform(t: pa.Table) -> pa.Table:
    """Every column of the current schema, in its order and type; optional columns an older
    minor version did not write are all null."""
    schema = current_schema().arrow()
    cols = []
    for f in schema:
        if f.name in t.column_names:
            c = t.column(f.name)
            cols.append(c if c.type == f.type else c.cast(f.type))
        else:
            cols.append(pa.chunked_array([pa.nulls(t.num_rows, type=f.type)]))
    return pa.Table.from_arrays(cols, schema=schema)


def _records(table: pa.Table, task: ShardTask) -> list[EpisodeRecord]:
    """One record per episode as views of the shard's columns (for the MCAP twin and the row
    group cut); actions of each episode's last row are left out, as `table_to_record` does."""
    from dlo_data.store.arrow_table import decode_rows

    r = decode_rows(table, current_schema().n_segments)
    ends = np.cumsum(task.rows)
    starts = ends - task.rows
    at = pa.array(starts, type=pa.int64())
    labels = {k: table.column(k).take(at).to_pylist() for k in ("source", "rope_id", "recipe_id")}
    out = []
    for k, (a, b) in enumerate(zip(starts.tolist(), ends.tolist())):
        out.append(EpisodeRecord(
            episode_id=int(task.new_id[k]), states=r.states[a:b], active=r.active[a : b - 1],
            index=r.index[a : b - 1], delta=r.delta[a : b - 1], source=labels["source"][k],
            rope_id=labels["rope_id"][k], recipe_id=labels["recipe_id"][k],
            timestamps=r.timestamp[a:b]))
    return out


def write_release_shard(task: ShardTask) -> ShardDone:
    """Gather, renumber and write one shard (Parquet and, if asked, its MCAP twin)."""
    from dlo_data.shard_checks import stats_of_rows
    from dlo_data.store.arrow_table import actions_of, states_of
    from dlo_data.store.shard_sink import write_shard

    table = release_table(_gather(task), task.new_id, task.rows)
    records = _records(table, task)
    act, idx, dl = actions_of(table)
    stats = stats_of_rows(states_of(table), act, idx, dl, table.column("episode_id").to_numpy())
    starts = None
    if task.mcap_path is not None:
        starts = {int(e): float(s) for e, s in zip(task.new_id, task.mcap_start_s)}
    entry = write_shard(  # row groups checked on every read, as the writer's
        Path(task.root), task.shard_id, table, records, parquet_path=task.parquet_path,
        mcap_path=task.mcap_path, metadata=task.metadata, mcap_starts=starts)
    return ShardDone(entry, stats, int(table.nbytes))
