"""Release shards made from their episodes' stored rows with Arrow operations, in two kinds
of unit of work for `release --jobs` (`dlo_data.jobs.ordered_map`).

1. `split_input_shard`, one per input shard: its files hashed against the manifest (a release
   seals data), each row group decoded once (its CRC-32 checked first), each episode's rows
   appended to the part file of the release shard it goes to (uncompressed Arrow IPC in the
   work folder, CRC-32 recorded), and each episode's duration for the MCAP timeline.
2. `write_release_shard`, one per release shard: its parts memory-mapped (CRC-32 checked),
   its rows put in order, renumbered and filled (`rows.release_table`) on whole columns,
   never row by row, its statistics from one pass (`dlo_data.shard_checks.stats_of_rows`),
   then written through the store's shard sink (Parquet and the MCAP twin).

Everything a unit needs travels in its arguments, so a shard is the same bytes whichever
process makes it and in whatever order. Decoding each input row group once matters because a
small split's episodes are scattered over every row group of the inputs: gathering them from
the inputs directly decoded the inputs once per split.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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


@dataclass
class Part:
    """The rows one input shard gives one release shard: an uncompressed Arrow IPC file in
    the release's work folder, with the CRC-32 of its bytes as written."""

    path: str
    crc32: int


@dataclass
class InputSplit:
    """What `split_input_shard` hands back, per wanted episode (in the order asked)."""

    durations: np.ndarray  # last minus first timestamp, seconds
    offsets: np.ndarray  # first row of the episode in its release shard's part
    parts: dict[int, Part]  # release shard id -> part


def _flush(writers: dict[int, tuple[Any, Any, Any]], pending: dict[int, list[pa.Table]],
           dest: int, parts_dir: Path, tag: int) -> None:
    from dlo_data.store.checksums import HashingSink

    tables = pending.pop(dest, [])
    if not tables:
        return
    table = pa.concat_tables(tables).combine_chunks()
    if dest not in writers:
        f = open(parts_dir / f"{dest:05d}-{tag:05d}.arrow", "wb")  # noqa: SIM115 - kept open
        sink = HashingSink(f)
        writers[dest] = (f, sink, pa.ipc.new_file(sink, table.schema))
    writers[dest][2].write_table(table)


def split_input_shard(shard: InputShard, row: np.ndarray, rows: np.ndarray, orig_id: np.ndarray,
                      dest: np.ndarray, parts_dir: str, tag: int) -> InputSplit:
    """One input shard's part of a release, each of its row groups decoded once.

    Its files are hashed against the manifest first (a release seals data). Episode j (rows
    `row[j]` .. `row[j] + rows[j]`, id `orig_id[j]`) goes to release shard `dest[j]`: its rows,
    in the current schema's columns, are appended to that shard's part file (`tag` names this
    input shard). Each release shard then reads only its parts (`write_release_shard`)
    instead of decoding every input row group its scattered episodes touch (a validation
    split's episodes touch them all).
    """
    from dlo_data.store.atomic import sha256_file
    from dlo_data.store.row_groups import RowGroupCache
    from dlo_data.store.shard_reader import ShardReader

    for file, want in ((shard.parquet, shard.parquet_sha256), (shard.mcap, shard.mcap_sha256)):
        if file is not None and sha256_file(Path(file)) != want:
            raise DatasetCorruptError("sha256 differs from the manifest (corrupted)", file=file)
    n = len(row)
    durations, offsets = np.zeros(n), np.zeros(n, dtype=np.int64)
    cache: RowGroupCache[pa.Table] = RowGroupCache(lambda t, _first: _conform(t), keep=2)
    writers: dict[int, tuple[Any, Any, Any]] = {}
    pending: dict[int, list[pa.Table]] = {}
    pending_rows: dict[int, int] = {}
    filled: dict[int, int] = {}
    out = Path(parts_dir)
    # the one checked open: footer CRC-32 from the manifest, schema version, then each group's
    reader = ShardReader(shard.parquet, footer_crc32=shard.footer_crc32)
    try:
        for j in np.argsort(row, kind="stable").tolist():
            d = int(dest[j])
            t = cache.rows(reader, int(row[j]), int(rows[j]))  # each group's CRC-32 checked
            if t.num_rows != rows[j] or not np.array_equal(
                    t.column("episode_id").to_numpy(), np.full(t.num_rows, orig_id[j])):
                raise DatasetCorruptError("rows named by the episode index hold another "
                                          "episode", file=shard.parquet, episode=int(orig_id[j]))
            ts = t.column("timestamp")
            first, last = ts[0].as_py(), ts[t.num_rows - 1].as_py()  # a null stamp reads as 0
            durations[j] = float((last or 0.0) - (first or 0.0))
            offsets[j] = filled.get(d, 0)
            filled[d] = offsets[j] + t.num_rows
            pending.setdefault(d, []).append(t)
            pending_rows[d] = pending_rows.get(d, 0) + t.num_rows
            if pending_rows[d] >= FLUSH_ROWS:
                _flush(writers, pending, d, out, tag)
                pending_rows[d] = 0
        for d in list(pending):
            _flush(writers, pending, d, out, tag)
    finally:
        reader.close()
        for f, _sink, w in writers.values():
            w.close()
            f.close()
    parts = {d: Part(str(out / f"{d:05d}-{tag:05d}.arrow"), w[1].tail().crc32)
             for d, w in writers.items()}
    return InputSplit(durations, offsets, parts)


FLUSH_ROWS = 8192  # rows gathered for one release shard before they are written to its part


@dataclass
class ShardTask:
    """Everything one release shard is made of."""

    root: str  # the release's work folder
    shard_id: int
    parquet_path: str  # relative to root
    mcap_path: str | None
    metadata: dict[str, str]
    parts: list[Part]  # the parts its episodes are in
    part: np.ndarray  # per episode: index into `parts`
    offset: np.ndarray  # per episode: first row in that part
    rows: np.ndarray  # per episode: row count
    orig_id: np.ndarray  # per episode: id in its input
    new_id: np.ndarray  # per episode: id in the release
    mcap_start_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per episode


@dataclass
class ShardDone:
    entry: ShardEntry
    stats: StatsAccumulator
    num_bytes: int  # Arrow size of the rows (the card's `num_bytes`)


def _read_part(part: Part) -> pa.Table:
    """A part file, its CRC-32 checked (it crossed the disk), memory-mapped (zero copy)."""
    buf = pa.memory_map(part.path).read_buffer()
    if zlib.crc32(memoryview(buf)) != part.crc32:
        raise DatasetCorruptError("a release part file changed on disk between its writing and "
                                  "its reading (CRC-32 differs)", file=part.path)
    return pa.ipc.open_file(buf).read_all()


def _gather(task: ShardTask) -> pa.Table:
    """The stored rows of the task's episodes, in order, in the current schema's columns."""
    tables = [_read_part(p) for p in task.parts]
    base = np.cumsum([0] + [t.num_rows for t in tables])
    start = base[task.part] + task.offset
    table = pa.concat_tables(tables) if tables else current_schema().arrow().empty_table()
    total = int(task.rows.sum())
    if table.num_rows != total or not np.array_equal(start, np.cumsum(task.rows) - task.rows):
        idx = np.repeat(start - (np.cumsum(task.rows) - task.rows), task.rows) + np.arange(total)
        table = table.take(pa.array(idx, type=pa.int64()))
    table = table.combine_chunks()
    if not np.array_equal(table.column("episode_id").to_numpy(),
                          np.repeat(task.orig_id, task.rows)):  # pragma: no cover - our parts
        raise DatasetCorruptError("a release part holds other rows than planned",
                                  file=task.parts[0].path if task.parts else None)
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
