"""MCAP shards: the same episodes as the Parquet twin, for inspection in Foxglove.

Topics: `/rope/points` (foxglove.PointCloud of the 70 segments, the exact state: float32 x/y/z in
the JSON twin, float32 values as FLOAT64 fields in the protobuf one, store/mcap_proto.py),
`/rope/scene` (foxglove.SceneUpdate: the rope as a line strip, plus a grasp sphere and a
delta arrow per active hand), `/tf` (foxglove.FrameTransform world -> table, identity: the 3D
panel has its frame without setup), `/rope/state` and `/rope/action` (dlo_data.RopeState and
dlo_data.BimanualAction: every field of the row), and in the protobuf twin `/rope/columns`
(dlo_data.RopeColumns, generated from the schema: the row's diagnostic and quality columns,
any column the schema adds included; store/mcap_columns.py).

One timeline for all shards: every episode owns its own time range on the log clock, so opening
several shards of a dataset in Foxglove lays them side by side instead of on top of each other.
Episode e starts at `episode_start_s(e)` = e x 3600 s unless the caller passes its own starts
(a release packs its episodes end to end, 1 s apart, in file order across all its shards);
within an episode the log time is the start plus the state's timestamp minus the episode's first
timestamp. `/rope/state` and `/rope/action` name their episode and step (and `/rope/state` the
original `timestamp`), the rope entity of `/rope/scene` carries them as metadata, and every
shard holds a `dlo_data.timeline` metadata record (episode id -> start and end, ns) with the
rule; docs/interop.md has the details.

Encoding (issue 34): protobuf by default, Foxglove's own schemas for the Foxglove topics and
ours (`store/proto_schemas.py`) registered in the file, the messages written as numpy byte
columns (`store/mcap_proto.py`, `store/proto_columns.py`). `encoding="json"` writes the JSON
twin every file had before (JSON Schemas of `store/mcap_schemas.py`, the point buffer in
base64); both are read and validated (`iter_mcap_state_batches`).
"""

from __future__ import annotations

import base64
import json
import os
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dlo_data.errors import DatasetCorruptError, DloDataError
from dlo_data.records import EpisodeRecord
from dlo_data.schema import HANDS
from dlo_data.store.mcap_proto import HAND_COLORS, arrow_values
from dlo_data.store.mcap_schemas import TOPICS

_FLOAT32 = 7  # foxglove.NumericType.FLOAT32
_LINE_STRIP = 0  # foxglove.LineType.LINE_STRIP
# the viewer's (viewer.js) and the PNG/GIF views' hand colours, #1d4ed8 and #c026d3 (one
# definition for both encodings: store/mcap_proto.py)
_HAND_COLORS = {hand: dict(zip("rgba", rgba)) for hand, rgba in HAND_COLORS.items()}
_ROPE_COLOR = {"r": 0.2, "g": 0.2, "b": 0.2, "a": 1.0}
EPISODE_SLOT_S = 3600.0  # default: episode e starts at e hours on the log clock
EPISODE_GAP_S = 1.0  # between packed episodes (a release), and the slack inside a slot
FRAME = "table"
ROOT_FRAME = "world"
_MAX_NS = (1 << 64) - 1
_IDENTITY = {"x": 0, "y": 0, "z": 0, "w": 1}
_ORIGIN = {"x": 0, "y": 0, "z": 0}


def episode_start_s(episode_id: int) -> float:
    """Default place of an episode on the shared log clock (seconds)."""
    return float(episode_id) * EPISODE_SLOT_S


def packed_starts(records: Sequence[EpisodeRecord], clock_s: float = 0.0
                  ) -> tuple[dict[int, float], float]:
    """Episodes end to end in the given order from `clock_s`, `EPISODE_GAP_S` apart: a compact
    shared timeline. Returns the starts and the clock after the last episode (for the next
    shard)."""
    out = {}
    for rec in records:
        out[rec.episode_id] = clock_s
        clock_s += episode_duration_s(rec) + EPISODE_GAP_S
    return out, clock_s


def episode_duration_s(rec: EpisodeRecord) -> float:
    ts = rec.timestamps_or_default()
    return float(ts[-1] - ts[0])


def _log_times(rec: EpisodeRecord, start_s: float, room_s: float | None) -> np.ndarray:
    """Log time (ns) of every state: start + (timestamp - first timestamp).

    An episode longer than its slot (`room_s`, default layout only) is squeezed to fit with
    evenly spaced steps, so it never runs into the next episode; its true times stay in
    `/rope/state.timestamp`.
    """
    ts = rec.timestamps_or_default()
    rel = ts - ts[0]
    if room_s is not None and rel[-1] > room_s:
        rel = np.linspace(0.0, room_s, len(ts))
    t_ns = np.round((start_s + rel) * 1e9)
    if t_ns[-1] > _MAX_NS or t_ns[0] < 0:
        raise DloDataError(f"episode {rec.episode_id} does not fit on the MCAP clock "
                           f"(start {start_s:.0f} s)", episode=rec.episode_id)
    return t_ns.astype(np.uint64)


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


# -- the documents: one builder per message kind, used with real values (reference_messages)
# and with holes (the column templates of the fast path), so both write the same keys in the
# same order.
def _point_cloud_doc(time: Any, data: Any, episode_id: Any, step: Any) -> dict:
    return {
        "timestamp": time,
        "frame_id": FRAME,
        "pose": {"position": _ORIGIN, "orientation": _IDENTITY},
        "point_stride": 12,
        "fields": [{"name": n, "offset": 4 * i, "type": _FLOAT32} for i, n in enumerate("xyz")],
        "data": data,
        "episode_id": episode_id, "step": step,
    }


def _point_cloud(points: np.ndarray, t_ns: int, episode_id: int, step: int) -> dict:
    data = base64.b64encode(np.ascontiguousarray(points, dtype="<f4").tobytes()).decode()
    return _point_cloud_doc(_time(t_ns), data, episode_id, step)


def _frame_transform_doc(time: Any) -> dict:
    return {"timestamp": time, "parent_frame_id": ROOT_FRAME, "child_frame_id": FRAME,
            "translation": _ORIGIN, "rotation": _IDENTITY}


def _frame_transform(t_ns: int) -> dict:
    return _frame_transform_doc(_time(t_ns))


def _entity(time: Any, name: str) -> dict:
    return {"timestamp": time, "frame_id": FRAME, "id": name,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
            "lines": [], "arrows": [], "spheres": []}


def _scene_doc(rope_time: Any, points: list, grasps_time: Any, arrows: list, spheres: list,
               episode_id: Any, step: Any) -> dict:
    rope = _entity(rope_time, "rope")
    rope["lines"].append({
        "type": _LINE_STRIP, "pose": {"position": _ORIGIN, "orientation": _IDENTITY},
        "thickness": 0.004, "scale_invariant": False,
        "points": points,
        "color": _ROPE_COLOR, "colors": [], "indices": [],
    })
    grasps = _entity(grasps_time, "grasps")
    grasps["arrows"] = arrows
    grasps["spheres"] = spheres
    return {"deletions": [], "entities": [rope, grasps], "episode_id": episode_id, "step": step}


def _arrow_doc(hand: str, position: list, values: list) -> dict:
    """values: orientation z and w (a yaw about +z), shaft length, head length."""
    qz, qw, shaft, head = values
    return {
        "pose": {"position": dict(zip("xyz", position)),
                 "orientation": {"x": 0, "y": 0, "z": qz, "w": qw}},
        "shaft_length": shaft, "shaft_diameter": 0.003,
        "head_length": head, "head_diameter": 0.008,
        "color": _HAND_COLORS[hand],
    }


def _sphere_doc(hand: str, position: list) -> dict:
    return {"pose": {"position": dict(zip("xyz", position)), "orientation": _IDENTITY},
            "size": {"x": 0.015, "y": 0.015, "z": 0.015}, "color": _HAND_COLORS[hand]}


def _scene(points: np.ndarray, t_ns: int, action: dict | None, episode_id: int, step: int
           ) -> dict:
    """The rope as a line strip through the segment centres (rounded to 10 um, for drawing;
    the exact float32 state is in /rope/points), and the grasp markers: a sphere on each
    grasped segment and an arrow along its commanded delta (none on the last state), their
    numbers rounded to 1e-9."""
    strip = [{"x": x, "y": y, "z": z}
             for x, y, z in np.round(np.asarray(points, np.float64), _STRIP_DECIMALS).tolist()]
    arrows, spheres = [], []
    for hand in HANDS:
        a = (action or {}).get(hand)
        if not a or not a["active"]:
            continue
        pos = np.round(np.asarray(points[a["index"]], np.float64), _MARKER_DECIMALS).tolist()
        vals = [float(np.round(v, _MARKER_DECIMALS))
                for v in arrow_values(np.asarray(a["delta"], np.float64))]
        arrows.append(_arrow_doc(hand, pos, vals))
        spheres.append(_sphere_doc(hand, pos))
    return _scene_doc(_time(t_ns), strip, _time(t_ns), arrows, spheres, episode_id, step)


def _state_doc(episode_id: Any, step: Any, source: Any, rope_id: Any, recipe_id: Any,
               timestamp: Any, n_segments: Any) -> dict:
    return {"episode_id": episode_id, "step": step, "source": source, "rope_id": rope_id,
            "recipe_id": recipe_id, "timestamp": timestamp, "n_segments": n_segments}


def _action_doc(episode_id: Any, step: Any, hands: list) -> dict:
    out: dict = {"episode_id": episode_id, "step": step}
    for hand, (active, index, delta) in zip(HANDS, hands):
        out[hand] = {"active": active, "index": index, "delta": delta}
    return out


def _action_dict(rec: EpisodeRecord, t: int) -> dict:
    return _action_doc(rec.episode_id, t, [
        (bool(rec.active[t, h]), int(rec.index[t, h]), [float(x) for x in rec.delta[t, h]])
        for h in range(len(HANDS))])


CHUNK_BYTES = 1 << 20  # uncompressed chunk size, as mcap's Writer (whole episodes per chunk)
_BATCH_ROWS = 2048  # states encoded together (bounded memory: ~8 KB of columns per state)
ZSTD_LEVEL: int | None = None  # mcap_file.FAST_ZSTD (None) or a zstd level
_MARKER_DECIMALS = 9  # grasp markers: 1 nm / 1e-9, fixed point (the line strip: 5, 10 um)
_STRIP_DECIMALS = 5
# message order within a state, and whether each is there: points, scene, state, tf, action
_ORDER = ("/rope/points", "/rope/scene", "/rope/state", "/tf", "/rope/action")


ENCODINGS = ("protobuf", "json")
DEFAULT_ENCODING = "protobuf"


def write_mcap_shard(records: Sequence[EpisodeRecord], path: Path,
                     starts: Mapping[int, float] | None = None, *,
                     workers: int | None = None, encoding: str = DEFAULT_ENCODING,
                     sha256: bool = False, table: pa.Table | None = None) -> str | None:
    """Write `records` to one MCAP file, each episode at its place on the shared timeline.
    With `sha256`, returns the file's sha256 (hex), taken as it is written (a caller that
    records the digest need not read the file back).

    `table`: the stored rows of `records` (one per state, in order), i.e. the table the
    Parquet twin is written from; the protobuf twin's `/rope/columns` carries its
    diagnostic and quality columns (store/mcap_columns.py), so both files hold the same
    values. Without it they are encoded from the records (`records_to_table`, which costs
    about a tenth of the MCAP write); a release's records carry no diagnostics, so a caller
    that has the table passes it.

    `starts` (episode id -> seconds) overrides the default `episode_start_s` layout, e.g. with
    `packed_starts` over every episode of a release. Messages are encoded many states at a
    time as numpy byte columns and written a chunk at a time (`store/mcap_file.py`).
    `encoding`: "protobuf" (the default: Foxglove's own protobuf schemas and ours,
    `_encode_rows_proto`, one layout for any values; tests/test_mcap_proto.py holds it to the
    official classes) or "json" (what every file was before, `_encode_rows`: episodes whose
    values its fixed-point columns cannot hold exactly, |x| too large or non-finite, go
    through the reference dict builders and `json.dumps`, the same documents either way,
    tests/test_mcap_encode.py). `workers` threads (default `default_workers()`) encode
    batches at once; the file is the same for any count.
    """
    if workers is None:
        workers = default_workers()
    if encoding not in ENCODINGS:
        raise ValueError(f"MCAP encoding {encoding!r}: one of {', '.join(ENCODINGS)}")
    from dlo_data.store.mcap_file import ChunkedWriter

    with open(path, "wb") as f:
        w = ChunkedWriter(f, sha256=sha256)
        carried: tuple = ()
        if encoding == "protobuf":
            from dlo_data.store import mcap_columns as MC
            from dlo_data.store.proto_schemas import topics

            w.start(profile="", library="dlo-data")
            channels = {topic: w.register(topic, name, fds, schema_encoding="protobuf",
                                          message_encoding="protobuf")
                        for topic, (name, fds) in topics().items()}
            carried = MC.carried()
            if carried:
                channels[MC.TOPIC] = w.register(MC.TOPIC, MC.MESSAGE, MC.descriptor_set(carried),
                                                schema_encoding="protobuf",
                                                message_encoding="protobuf")
                table = _stored_rows(records, table)
            encode_rows: Callable[..., Any] = _encode_rows_proto
        else:
            w.start(profile="", library="dlo-data")
            channels = {topic: w.register(topic, name, json.dumps(schema).encode(),
                                          schema_encoding="jsonschema", message_encoding="json")
                        for topic, (name, schema) in TOPICS.items()}
            encode_rows = _encode_rows
        ids = [channels[t] for t in _ORDER] + ([channels[MC.TOPIC]] if carried else [])
        row0 = np.cumsum([0] + [r.states.shape[0] for r in records]).tolist()
        timeline: dict[str, list[int]] = {}
        logs = []
        for rec in records:
            e = rec.episode_id
            if starts is not None:
                log = _log_times(rec, float(starts[e]), None)
            else:
                log = _log_times(rec, episode_start_s(e), EPISODE_SLOT_S - EPISODE_GAP_S)
            timeline[str(e)] = [int(log[0]), int(log[-1])]
            logs.append(log)

        def encode(batch: list[int]) -> list:
            rows = None
            if carried and table is not None:  # the batch's stored rows (records in order)
                a, b = row0[batch[0]], row0[batch[-1] + 1]
                rows = (table.slice(a, b - a), carried)
            return _build_chunks([records[i] for i in batch], [logs[i] for i in batch], ids,
                                 partial(encode_rows, columns=rows) if rows else encode_rows)

        for built in _in_order(encode, list(_batches(records)), workers):
            for chunk in built:
                w.write_chunk(chunk)
        w.add_metadata("dlo_data.timeline", {
            "rule": ("log time = episode start + (timestamp - first timestamp of the episode); "
                     "episodes: episode id -> [first, last] log time in ns"),
            "layout": "default: episode_id x 3600 s" if starts is None else "packed",
            "episodes": json.dumps(timeline, separators=(",", ":")),
        })
        w.finish()
    return w.digest() if sha256 else None


def _stored_rows(records: Sequence[EpisodeRecord], table: pa.Table | None) -> pa.Table:
    """`table` checked to hold one row per state of `records`, else the records' own rows."""
    rows = sum(r.states.shape[0] for r in records)
    if table is None:
        from dlo_data.store.arrow_table import records_to_table

        return records_to_table(records) if records else pa.table({})
    if table.num_rows != rows:
        raise ValueError(f"MCAP twin: the table has {table.num_rows} rows, the records {rows} "
                         "states")
    return table


def default_workers() -> int:
    """Threads that encode a shard's MCAP batches: one per core, at most 4 (numpy and zstd
    release the GIL for the bulk of the work)."""
    return max(1, min(4, os.cpu_count() or 1))


def _in_order(fn: Callable[[Any], Any], items: list, workers: int) -> Iterator[Any]:
    """fn(item) for every item, in order; `workers` > 1 runs them in threads with at most
    2 x workers results waiting (bounded memory). Same output either way."""
    if workers <= 1 or len(items) <= 1:
        yield from map(fn, items)
        return
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mcap-encode") as pool:
        pending: deque = deque()
        it = iter(items)
        try:
            for item in it:
                pending.append(pool.submit(fn, item))
                if len(pending) >= 2 * workers:
                    break
            while pending:
                yield pending.popleft().result()
                for item in it:
                    pending.append(pool.submit(fn, item))
                    break
        finally:  # an error or an interrupt: do not encode what nobody will write
            for fut in pending:
                fut.cancel()


def _build_chunks(recs: list[EpisodeRecord], logs: list[np.ndarray], ids: list[int],
                  encode_rows: Callable[..., tuple[memoryview, np.ndarray]]) -> list:
    from dlo_data.store.mcap_file import build_chunk

    return [build_chunk(c, compression_level=ZSTD_LEVEL)
            for c in _encode_chunks(recs, logs, ids, encode_rows)]


def _batches(records: Sequence[EpisodeRecord]) -> Iterator[list[int]]:
    """Indices of records encoded together: ~_BATCH_ROWS states of one segment count."""
    batch: list[int] = []
    rows = 0
    for i, rec in enumerate(records):
        if batch and (rows + rec.states.shape[0] > _BATCH_ROWS
                      or rec.states.shape[1:] != records[batch[0]].states.shape[1:]):
            yield batch
            batch, rows = [], 0
        batch.append(i)
        rows += rec.states.shape[0]
    if batch:
        yield batch


def _encode_chunks(recs: list[EpisodeRecord], logs: list[np.ndarray], ids: list[int],
                   encode_rows: Callable[..., tuple[memoryview, np.ndarray]] | None = None
                   ) -> Iterator:
    """The batch's message records cut into chunks of whole episodes (~CHUNK_BYTES each)."""
    from dlo_data.store.mcap_file import ChunkMessages

    log = np.concatenate(logs)
    # sizes: (rows, 5) record bytes, 0 = absent
    flat, sizes = (encode_rows or _encode_rows)(recs, log, ids)
    row_end = np.cumsum(sizes.sum(axis=1))
    msg_off = (row_end - sizes.sum(axis=1))[:, None] + np.cumsum(sizes, axis=1) - sizes
    ep_end = np.cumsum([r.states.shape[0] for r in recs])
    r0 = 0
    for k, r1 in enumerate(ep_end):
        b0 = int(row_end[r0 - 1]) if r0 else 0
        if int(row_end[r1 - 1]) - b0 < CHUNK_BYTES and k + 1 < len(ep_end):
            continue
        index = {}
        for j, ch in enumerate(ids):
            present = sizes[r0:r1, j] > 0
            index[ch] = (log[r0:r1][present], msg_off[r0:r1, j][present] - b0)
        yield ChunkMessages(records=flat[b0:int(row_end[r1 - 1])], index=index,
                            start_time=int(log[r0:r1].min()), end_time=int(log[r0:r1].max()))
        r0 = int(r1)


def _rows(recs: list[EpisodeRecord]) -> dict[str, np.ndarray]:
    """Per-state arrays of a batch (one row per state; action fields zero on last states)."""
    n = sum(r.states.shape[0] for r in recs)
    n_hands = len(HANDS)
    active = np.zeros((n, n_hands), bool)
    index = np.zeros((n, n_hands), np.int64)
    delta = np.zeros((n, n_hands, 2), np.float64)
    has_action = np.zeros(n, bool)
    at = 0
    for r in recs:
        t = r.n_transitions
        active[at:at + t] = r.active
        index[at:at + t] = r.index
        delta[at:at + t] = r.delta
        has_action[at:at + t] = True
        at += r.states.shape[0]
    counts = [r.states.shape[0] for r in recs]
    return {
        "states": np.concatenate([r.states for r in recs]),
        "episode": np.repeat([r.episode_id for r in recs], counts),
        "step": np.concatenate([np.arange(c) for c in counts]),
        "timestamp": np.concatenate([r.timestamps_or_default() for r in recs]),
        "active": active, "index": index, "delta": delta, "has_action": has_action,
    }


def _encodable(recs: list[EpisodeRecord], rows: dict[str, np.ndarray]) -> bool:
    """The fixed-point columns are exact for these values (else: the reference encoder)."""
    from dlo_data.store import json_columns as J

    return (J.fixed_fits(rows["states"], _MARKER_DECIMALS)
            and bool(np.isfinite(rows["timestamp"]).all())
            and J.fixed_fits(rows["delta"] * 1.5, _MARKER_DECIMALS)  # arrow lengths too
            and all(0 <= i < r.states.shape[1] for r in recs for i in (r.index.min(initial=0),
                                                                          r.index.max(initial=0))))


def _encode_rows_proto(recs: list[EpisodeRecord], log: np.ndarray, ids: list[int],
                       columns: tuple[pa.Table, Sequence[Any]] | None = None
                       ) -> tuple[memoryview, np.ndarray]:
    """`_encode_rows` in protobuf (store/mcap_proto.py): one layout for any values.
    `columns`: the batch's stored rows and the columns `/rope/columns` carries of them
    (store/mcap_columns.py), channel `ids[5]`."""
    from dlo_data.store.mcap_proto import encode_rows

    per_episode = {k: [getattr(r, k).encode() for r in recs]
                   for k in ("source", "rope_id", "recipe_id")}
    rows = _rows(recs)
    extra = []
    if columns is not None:
        from dlo_data.store import mcap_columns as MC

        table, specs = columns
        extra.append(MC.encode(rows["episode"], rows["step"], MC.table_values(table, specs),
                               specs))
    return encode_rows(rows, recs[0].states.shape[1], log, ids, per_episode,
                       [r.states.shape[0] for r in recs], extra)


def _encode_rows(recs: list[EpisodeRecord], log: np.ndarray, ids: list[int]
                 ) -> tuple[memoryview, np.ndarray]:
    """Every message record of a batch, state after state in `_ORDER`: the concatenated bytes
    and (rows, 5) record sizes (0 where a state has no such message). A topic's messages
    all have the same width in a batch: the unused width of numbers and of absent grasp
    markers is JSON whitespace (outside any string), so the documents parse as the compact
    text would, and the records are block copies of whole columns."""
    from dlo_data.store.mcap_file import MSG_HEADER_BYTES, message_headers

    rows = _rows(recs)
    if not _encodable(recs, rows):
        return _encode_rows_reference(recs, log, ids)
    n = len(log)
    step = rows["step"]
    present = np.ones((n, len(_ORDER)), bool)
    present[:, 3] = step == 0
    present[:, 4] = rows["has_action"]
    texts = [_points_text(rows, log), _scene_text(rows, log), _state_text(recs, rows),
             _tf_text(log), _action_text(rows)]
    heads = []
    for j, text in enumerate(texts):
        np.maximum(text, np.uint8(ord(" ")), out=text)  # unused width: JSON whitespace
        heads.append(message_headers(ids[j], np.full(n, text.shape[1]), step, log))
    record = np.array([MSG_HEADER_BYTES + t.shape[1] for t in texts])
    sizes = np.where(present, record, 0)
    row_bytes = sizes.sum(axis=1)
    out = np.empty(int(row_bytes.sum()), np.uint8)
    # rows in runs of the same messages (per episode: first state, middle, last); each run is
    # a (rows, width) block of the output, filled column block by column block
    kind = present @ (1 << np.arange(len(_ORDER)))
    cuts = np.flatnonzero(np.diff(kind)) + 1
    at = 0
    for r0, r1 in zip(np.r_[0, cuts].tolist(), np.r_[cuts, n].tolist()):
        width = int(row_bytes[r0])
        block = out[at:at + (r1 - r0) * width].reshape(r1 - r0, width)
        c = 0
        for j in np.flatnonzero(present[r0]).tolist():
            block[:, c:c + MSG_HEADER_BYTES] = heads[j][r0:r1]
            c += MSG_HEADER_BYTES
            block[:, c:c + texts[j].shape[1]] = texts[j][r0:r1]
            c += texts[j].shape[1]
        at += (r1 - r0) * width
    return out.data, sizes  # a memoryview of the buffer


def _time_cols(log: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from dlo_data.store import json_columns as J

    sec, nsec = np.divmod(log.astype(np.uint64), np.uint64(1_000_000_000))
    return J.integers(sec.astype(np.int64)), J.integers(nsec.astype(np.int64))


def _points_text(rows: dict[str, np.ndarray], log: np.ndarray) -> np.ndarray:
    from dlo_data.store import json_columns as J

    n = len(log)
    tpl = J.Template(_point_cloud_doc(
        {"sec": J.hole(0), "nsec": J.hole(1)}, J.hole(2), J.hole(3), J.hole(4)))
    raw = np.ascontiguousarray(rows["states"], dtype="<f4")
    b64 = np.frombuffer(base64.b64encode(raw.tobytes()), np.uint8).reshape(n, -1)
    quote = J.const('"', n)
    sec, nsec = _time_cols(log)
    return J.join(tpl.fill(n, [sec, nsec, J.join([quote, b64, quote]),
                               J.integers(rows["episode"]), J.integers(rows["step"])]))


def _scene_text(rows: dict[str, np.ndarray], log: np.ndarray) -> np.ndarray:
    from dlo_data.store import json_columns as J

    n = len(log)
    pts = rows["states"]
    strip = _strip_text(pts)
    arrows, spheres = [], []
    hands_on = rows["active"] & rows["has_action"][:, None]
    for h, hand in enumerate(HANDS):
        idx = rows["index"][:, h]
        p = pts[np.arange(n), idx].astype(np.float64)
        arrow = arrow_values(rows["delta"][:, h])
        atpl = J.Template(_arrow_doc(hand, [J.hole(i) for i in range(3)],
                                     [J.hole(i) for i in range(3, 7)]))
        pos = [J.fixed(p[:, c], _MARKER_DECIMALS) for c in range(3)]
        a_col = J.join(atpl.fill(n, pos + [J.fixed(v, _MARKER_DECIMALS) for v in arrow]))
        stpl = J.Template(_sphere_doc(hand, [J.hole(i) for i in range(3)]))
        s_col = J.join(stpl.fill(n, pos))
        a_col[~hands_on[:, h]] = 0
        s_col[~hands_on[:, h]] = 0
        arrows.append(a_col)
        spheres.append(s_col)
    # a comma before a hand's marker when an earlier hand has one too
    commas = [np.where(hands_on[:, h] & hands_on[:, :h].any(axis=1), ord(","), 0)
              .astype(np.uint8)[:, None] for h in range(1, len(HANDS))]
    sec, nsec = _time_cols(log)
    tpl = J.Template(_scene_doc({"sec": J.hole(0), "nsec": J.hole(1)}, [J.hole(2)],
                                {"sec": J.hole(3), "nsec": J.hole(4)}, [J.hole(5)], [J.hole(6)],
                                J.hole(7), J.hole(8)))
    # a list's one hole stands for its whole content: ["<<hole>>"] -> [a,b,...] or []
    return J.join(tpl.fill(n, [sec, nsec, strip, sec, nsec, J.join(_interleave(arrows, commas)),
                               J.join(_interleave(spheres, commas)),
                               J.integers(rows["episode"]), J.integers(rows["step"])]))


def _strip_text(pts: np.ndarray) -> np.ndarray:
    """The line strip's points, `{"x":..,"y":..,"z":..},` per segment (no comma after the
    last), one row per state."""
    from dlo_data.store import json_columns as J

    n, n_seg = pts.shape[:2]
    ptpl = J.Template({"x": J.hole(0), "y": J.hole(1), "z": J.hole(2)})
    codes = J.fixed8(pts, _STRIP_DECIMALS)
    if codes is None:  # a coordinate of 10 m or more: byte columns, slower
        num = J.fixed(pts, _STRIP_DECIMALS)  # (n, n_seg, 3, w)
        m = n * n_seg
        point = J.join(ptpl.fill(m, [num[:, :, c].reshape(m, -1) for c in range(3)])
                       + [J.const(",", m)]).reshape(n, n_seg, -1)
    else:  # one packed record per point: constant pieces and three uint64 numbers
        pieces = ptpl.pieces + [b","]
        pieces[-2:] = [pieces[-2] + pieces[-1]]
        fields = []
        for i, piece in enumerate(pieces):
            fields.append((f"k{i}", f"S{len(piece)}"))
            if i < 3:
                fields.append((f"v{i}", "<u8"))
        rec = np.empty((n, n_seg), np.dtype(fields))
        for i, piece in enumerate(pieces):
            rec[f"k{i}"] = piece
            if i < 3:
                rec[f"v{i}"] = codes[:, :, i]
        point = rec.view(np.uint8).reshape(n, n_seg, -1)
    point[:, -1, -1] = 0  # no comma after the last point
    return point.reshape(n, -1)


def _interleave(cols: list[np.ndarray], seps: list[np.ndarray]) -> list[np.ndarray]:
    out = [cols[0]]
    for sep, c in zip(seps, cols[1:]):
        out += [sep, c]
    return out


def _state_text(recs: list[EpisodeRecord], rows: dict[str, np.ndarray]) -> np.ndarray:
    from dlo_data.store import json_columns as J

    n = len(rows["step"])
    counts = [r.states.shape[0] for r in recs]
    tpl = J.Template(_state_doc(*(J.hole(i) for i in range(7))))
    per_ep = [J.texts([json.dumps(getattr(r, k)).encode() for r in recs])
              for k in ("source", "rope_id", "recipe_id")]
    strs = [np.repeat(c, counts, axis=0) for c in per_ep]
    n_seg = np.repeat([r.states.shape[1] for r in recs], counts)
    return J.join(tpl.fill(n, [J.integers(rows["episode"]), J.integers(rows["step"]), *strs,
                               J.reprs(rows["timestamp"]), J.integers(n_seg)]))


def _tf_text(log: np.ndarray) -> np.ndarray:
    from dlo_data.store import json_columns as J

    tpl = J.Template(_frame_transform_doc({"sec": J.hole(0), "nsec": J.hole(1)}))
    return J.join(tpl.fill(len(log), list(_time_cols(log))))


def _action_text(rows: dict[str, np.ndarray]) -> np.ndarray:
    from dlo_data.store import json_columns as J

    n = len(rows["step"])
    tpl = J.Template(_action_doc(J.hole(0), J.hole(1), [
        (J.hole(2 + 4 * h), J.hole(3 + 4 * h), [J.hole(4 + 4 * h), J.hole(5 + 4 * h)])
        for h in range(len(HANDS))]))
    true_false = J.texts([b"false", b"true"])
    d = J.reprs(rows["delta"])  # (n, hands, 2, w)
    cols = [J.integers(rows["episode"]), J.integers(rows["step"])]
    for h in range(len(HANDS)):
        cols += [true_false[rows["active"][:, h].astype(np.int64)],
                 J.integers(rows["index"][:, h]), d[:, h, 0], d[:, h, 1]]
    return J.join(tpl.fill(n, cols))


def _encode_rows_reference(recs: list[EpisodeRecord], log: np.ndarray, ids: list[int]
                           ) -> tuple[memoryview, np.ndarray]:
    """`_encode_rows` through the dict builders and json.dumps, one message at a time."""
    import struct

    out = []
    sizes = np.zeros((len(log), len(_ORDER)), np.int64)
    row = 0
    for rec in recs:
        for t, doc in enumerate(reference_messages(rec, log[row:row + rec.states.shape[0]])):
            t_ns = int(log[row])
            for j, topic in enumerate(_ORDER):
                if topic not in doc:
                    continue
                data = json.dumps(doc[topic], separators=(",", ":")).encode()
                rec_bytes = struct.pack("<BQHIQQ", 0x05, 22 + len(data), ids[j], t, t_ns,
                                        t_ns) + data
                sizes[row, j] = len(rec_bytes)
                out.append(rec_bytes)
            row += 1
    return memoryview(b"".join(out)), sizes


def reference_messages(rec: EpisodeRecord, log: np.ndarray) -> Iterator[dict[str, dict]]:
    """topic -> JSON document of every state of `rec` at log times `log` (ns): the definition
    of the MCAP content, one state at a time (the fast path is checked against it)."""
    ts = rec.timestamps_or_default()
    for t in range(rec.states.shape[0]):
        t_ns = int(log[t])
        action = _action_dict(rec, t) if t < rec.n_transitions else None
        msgs = {
            "/rope/points": _point_cloud(rec.states[t], t_ns, rec.episode_id, t),
            "/rope/scene": _scene(rec.states[t], t_ns, action, rec.episode_id, t),
            "/rope/state": _state_doc(rec.episode_id, t, rec.source, rec.rope_id,
                                      rec.recipe_id, float(ts[t]), int(rec.states.shape[1])),
        }
        if t == 0:
            msgs["/tf"] = _frame_transform(t_ns)
        if action is not None:
            msgs["/rope/action"] = action
        yield msgs


def iter_mcap_states(path: Path) -> Iterator[tuple[int, int, np.ndarray]]:
    """(episode_id, step, points (N, 3) float32) for every state, CRCs checked."""
    for episodes, steps, points in iter_mcap_state_batches(path):
        yield from zip(episodes.tolist(), steps.tolist(), points)


# the tail of a /rope/points message as write_mcap_shard writes it: "data":"...",<_POINTS_TAIL>
_POINTS_TAIL = re.compile(rb'","episode_id":(-?[0-9]+),"step":([0-9]+)}')


def iter_mcap_state_batches(path: Path, columns: Any = None
                            ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(episode ids, steps, points (k, N, 3) float32) of the states in each chunk, in file
    order, CRCs checked.

    Reads only `/rope/points`, whose messages name their episode and step (its schema says
    so); the compact layout this module writes is read from the message's tail and the point
    buffers of a chunk are base64-decoded at once, anything else through json.loads. Files
    from before the ids were in the point clouds (e.g. tests/data/old_newton_short) pair each point
    cloud with the `/rope/state` message of the same log time.

    `columns` (an `mcap_columns.Gathered`): a protobuf twin's `/rope/columns` messages are
    collected into it on the same pass (`mcap_proto.iter_state_batches`), for
    `mcap_columns.column_disagreements(..., gathered=)`.
    """
    from dlo_data.store.mcap_file import chunk_messages, iter_chunks

    try:
        with open(path, "rb") as f:
            from mcap.reader import make_reader

            summary = make_reader(f, validate_crcs=True).get_summary()
            if summary is None or not summary.chunk_indexes:
                yield from _batched(_iter_states_paired(path))
                return
            points = next((c for c in summary.channels.values()
                           if c.topic == "/rope/points"), None)
            if points is not None and points.message_encoding == "protobuf":
                from dlo_data.store.mcap_proto import iter_state_batches

                yield from iter_state_batches(f, summary, columns)
                return
            schema = summary.schemas.get(points.schema_id) if points is not None else None
            if points is None or schema is None or b'"episode_id"' not in schema.data:
                yield from _batched(_iter_states_paired(path))
                return
            f.seek(0)
            for data, _ in iter_chunks(f):
                msgs = [m for _c, _t, m in chunk_messages(data, {points.id})]
                if msgs:
                    yield _decode_points(msgs)
    except Exception as exc:  # any decode failure deep in mcap/zstd means a corrupt file
        raise DatasetCorruptError(f"unreadable MCAP file ({exc!r})", file=str(path)) from exc


def _decode_points(msgs: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids, b64 = [], []
    for m in msgs:
        tail = m.rfind(b'","episode_id":')
        head = m.rfind(b'"data":"', 0, tail) if tail > 0 else -1
        hit = _POINTS_TAIL.fullmatch(m, tail) if head >= 0 else None
        if hit is None or b'"' in m[head + 8:tail]:  # not our layout: the JSON way
            doc = json.loads(m)
            ids.append((int(doc["episode_id"]), int(doc["step"])))
            b64.append(doc["data"].encode())
        else:
            ids.append((int(hit.group(1)), int(hit.group(2))))
            b64.append(m[head + 8:tail])
    e, st = (np.array(c, np.int64) for c in zip(*ids))
    if len({len(b) for b in b64}) == 1 and len(b64[0]) % 16 == 0:  # whole (x, y, z) triples
        flat = np.frombuffer(base64.b64decode(b"".join(b64), validate=True), dtype="<f4")
        return e, st, flat.reshape(len(msgs), -1, 3)
    pts = [np.frombuffer(base64.b64decode(b), dtype="<f4").reshape(-1, 3) for b in b64]
    if len({p.shape for p in pts}) == 1:
        return e, st, np.stack(pts)
    out = np.empty(len(pts), dtype=object)  # mixed sizes: one array per state
    out[:] = pts
    return e, st, out


def _batched(states: Iterator[tuple[int, int, np.ndarray]]
             ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    for e, st, pts in states:
        one = np.empty(1, dtype=object)
        one[0] = pts
        yield np.array([e], np.int64), np.array([st], np.int64), one


def _iter_states_paired(path: Path) -> Iterator[tuple[int, int, np.ndarray]]:
    """Point clouds paired with /rope/state by log time, through the mcap reader in file
    order: older files, whose point clouds do not name their episode and step."""
    from mcap.reader import make_reader

    episode_by_time: dict[int, tuple[int, int]] = {}
    pending: dict[int, np.ndarray] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(
                topics=["/rope/state", "/rope/points"], log_time_order=False):
            doc = json.loads(message.data)
            if channel.topic == "/rope/state":
                key = (int(doc["episode_id"]), int(doc["step"]))
                if message.log_time in pending:
                    yield (*key, pending.pop(message.log_time))
                else:
                    episode_by_time[message.log_time] = key
            else:
                pts = np.frombuffer(base64.b64decode(doc["data"]), dtype="<f4").reshape(-1, 3)
                if message.log_time in episode_by_time:
                    yield (*episode_by_time.pop(message.log_time), pts)
                else:
                    pending[message.log_time] = pts
