"""The MCAP twin's messages in protobuf: built for a batch of states at once, and one at a time.

`encode_rows` writes every message record of a batch (the MCAP record header and the protobuf
message) as numpy byte columns (`store/proto_columns.py`); `reference_messages` builds the same
messages one state at a time with the official classes (`foxglove_schemas_protobuf`, and
`dlo_data.RopeState` / `dlo_data.BimanualAction` of `store/proto_schemas.py`): the definition
of the content, which tests/test_mcap_proto.py holds the fast path to.

Content (docs/interop.md): `/rope/points` the exact float32 state, as doubles (FLOAT64 x/y/z
fields) inside a 29-byte point that is byte for byte the line strip's serialized `Point3`
(field tag, length, three tagged doubles): the cloud's data and the strip's points are the same
bytes a few hundred bytes apart, which a chunk's zstd stores once; `/rope/scene` the rope as a
line strip (its entity's metadata: `episode_id`, `step`) through the segment centres and, per
active hand, a sphere on the grasped segment and an arrow along its delta (positions exact,
the arrow's orientation and lengths rounded to float32: drawing only); `/tf` world -> table
once per episode; `/rope/state` and `/rope/action` every field of the Parquet row they stand
for; `/rope/columns` (after them, every state) the row's other columns, diagnostics and
quality, in a message generated from the schema (`store/mcap_columns.py`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from functools import lru_cache
from typing import Any

import numpy as np

from dlo_data.records import EpisodeRecord
from dlo_data.schema import HANDS
from dlo_data.store import proto_columns as P

FRAME = "table"
ROOT_FRAME = "world"
POINT_STRIDE = 29  # a point of the cloud: the line strip's Point3 field (tag, length, 3 x 9)
POINT_OFFSETS = (3, 12, 21)  # x, y, z (FLOAT64) in it
ROPE_COLOR = (0.2, 0.2, 0.2, 1.0)
HAND_COLORS = {"left": (0x1D / 255, 0x4E / 255, 0xD8 / 255, 1.0),
               "right": (0xC0 / 255, 0x26 / 255, 0xD3 / 255, 1.0)}
LINE_THICKNESS = 0.004
SPHERE_SIZE = 0.015
SHAFT_DIAMETER, HEAD_DIAMETER = 0.003, 0.008
# message order within a state: points, scene, state, tf, action
ORDER = ("/rope/points", "/rope/scene", "/rope/state", "/tf", "/rope/action")


def strip_points(points: np.ndarray) -> np.ndarray:
    """The line strip's vertices: the float32 state as doubles (exact)."""
    return np.asarray(points, np.float32).astype(np.float64)


def point_bytes(points: np.ndarray) -> bytes:
    """The point cloud's data: each point as the line strip writes it (`LinePrimitive.points`,
    field 5, 27 bytes: x, y, z tagged doubles), `POINT_STRIDE` bytes a point."""
    import struct

    one = struct.Struct("<3sdsdsd")
    return b"".join(one.pack(b"\x2a\x1b\x09", x, b"\x11", y, b"\x19", z)
                    for x, y, z in strip_points(points).reshape(-1, 3).tolist())


def arrow_values(delta: np.ndarray) -> list[np.ndarray]:
    """(..., 2) deltas -> [qz, qw, shaft length, head length] of the arrows along them."""
    d = np.asarray(delta, np.float64)
    length = np.hypot(d[..., 0], d[..., 1])
    yaw = np.arctan2(d[..., 1], d[..., 0])
    return [np.sin(yaw / 2), np.cos(yaw / 2), np.maximum(length * 0.7, 1e-4),
            np.maximum(length * 0.3, 1e-4)]


def drawn_arrow_values(delta: np.ndarray) -> list[np.ndarray]:
    """`arrow_values` rounded to float32, as the protobuf twin draws them (drawing only, the
    exact delta is in /rope/action; a double of a float32 value has 29 zero low bits, which
    zstd packs)."""
    return [np.asarray(v).astype(np.float32).astype(np.float64) for v in arrow_values(delta)]


def _marker_on(active: np.ndarray, index: np.ndarray, n_seg: int) -> np.ndarray:
    """Hands that get a marker: active and grasping a segment that exists."""
    return active & (index >= 0) & (index < n_seg)


# -- one state at a time, with the official classes ------------------------------------------
def _classes() -> Any:
    import foxglove_schemas_protobuf as F  # noqa: F401
    from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.Pose_pb2 import Pose
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from google.protobuf.duration_pb2 import Duration
    from google.protobuf.timestamp_pb2 import Timestamp

    return dict(ArrowPrimitive=ArrowPrimitive, Color=Color, FrameTransform=FrameTransform,
                LinePrimitive=LinePrimitive, PackedElementField=PackedElementField,
                Point3=Point3, PointCloud=PointCloud, Pose=Pose, Quaternion=Quaternion,
                SceneEntity=SceneEntity, SceneUpdate=SceneUpdate,
                SpherePrimitive=SpherePrimitive, Vector3=Vector3, Duration=Duration,
                Timestamp=Timestamp)


def _color(c: Any, rgba: tuple[float, float, float, float]) -> Any:
    return c["Color"](r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _identity(c: Any) -> Any:
    return c["Pose"](position=c["Vector3"](), orientation=c["Quaternion"](w=1.0))


def _fields(c: Any) -> list:
    return [c["PackedElementField"](name=n, offset=o, type=8)
            for n, o in zip("xyz", POINT_OFFSETS)]


def _where(c: Any, episode_id: int, step: int) -> list:
    """The rope entity's metadata: its episode and step (shown by Foxglove on selection)."""
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair

    return [KeyValuePair(key="episode_id", value=str(episode_id)),
            KeyValuePair(key="step", value=str(step))]


def _entity(c: Any, t: Any, name: str) -> Any:
    return c["SceneEntity"](timestamp=t, frame_id=FRAME, id=name, lifetime=c["Duration"]())


def reference_messages(rec: EpisodeRecord, log: np.ndarray, table: Any = None
                       ) -> Iterator[dict[str, Any]]:
    """topic -> protobuf message of every state of `rec` at log times `log` (ns).

    `table`: the stored rows of `rec` (default: `records_to_table([rec])`), whose diagnostic
    and quality columns `/rope/columns` carries (`mcap_columns.reference_messages`)."""
    from dlo_data.store import mcap_columns as MC
    from dlo_data.store.proto_schemas import rope_class

    specs = MC.carried()
    if specs and table is None:
        from dlo_data.store.arrow_table import records_to_table

        table = records_to_table([rec])
    columns = MC.reference_messages(table, specs) if specs else iter(())
    c = _classes()
    state_cls, action_cls, hand_cls = (rope_class(n) for n in
                                       ("RopeState", "BimanualAction", "HandAction"))
    ts = rec.timestamps_or_default()
    n_seg = rec.states.shape[1]
    for t in range(rec.states.shape[0]):
        t_ns = int(log[t])
        stamp = c["Timestamp"](seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)
        pts = rec.states[t]
        msgs: dict[str, Any] = {"/rope/points": c["PointCloud"](
            timestamp=stamp, frame_id=FRAME, pose=_identity(c), point_stride=POINT_STRIDE,
            fields=_fields(c), data=point_bytes(pts))}
        rope = _entity(c, stamp, "rope")
        rope.metadata.extend(_where(c, rec.episode_id, t))
        rope.lines.append(c["LinePrimitive"](
            type=0, pose=_identity(c), thickness=LINE_THICKNESS,
            points=[c["Point3"](x=x, y=y, z=z) for x, y, z in strip_points(pts).tolist()],
            color=_color(c, ROPE_COLOR)))
        grasps = _entity(c, stamp, "grasps")
        has_action = t < rec.n_transitions
        for h, hand in enumerate(HANDS):
            if not has_action:
                continue
            idx = int(rec.index[t, h])
            if not _marker_on(np.asarray(rec.active[t, h]), np.asarray(idx), n_seg):
                continue
            x, y, z = np.asarray(pts[idx], np.float64).tolist()
            qz, qw, shaft, head = (float(v) for v in drawn_arrow_values(rec.delta[t, h]))
            grasps.arrows.append(c["ArrowPrimitive"](
                pose=c["Pose"](position=c["Vector3"](x=x, y=y, z=z),
                               orientation=c["Quaternion"](z=qz, w=qw)),
                shaft_length=shaft, shaft_diameter=SHAFT_DIAMETER, head_length=head,
                head_diameter=HEAD_DIAMETER, color=_color(c, HAND_COLORS[hand])))
            grasps.spheres.append(c["SpherePrimitive"](
                pose=c["Pose"](position=c["Vector3"](x=x, y=y, z=z),
                               orientation=c["Quaternion"](w=1.0)),
                size=c["Vector3"](x=SPHERE_SIZE, y=SPHERE_SIZE, z=SPHERE_SIZE),
                color=_color(c, HAND_COLORS[hand])))
        msgs["/rope/scene"] = c["SceneUpdate"](entities=[rope, grasps])
        msgs["/rope/state"] = state_cls(
            episode_id=rec.episode_id, step=t, source=rec.source, rope_id=rec.rope_id,
            recipe_id=rec.recipe_id, timestamp=float(ts[t]), n_segments=n_seg)
        if t == 0:
            msgs["/tf"] = c["FrameTransform"](
                timestamp=stamp, parent_frame_id=ROOT_FRAME, child_frame_id=FRAME,
                translation=c["Vector3"](), rotation=c["Quaternion"](w=1.0))
        if has_action:
            hands = {hand: hand_cls(active=bool(rec.active[t, h]), index=int(rec.index[t, h]),
                                    delta=[float(v) for v in rec.delta[t, h]])
                     for h, hand in enumerate(HANDS)}
            msgs["/rope/action"] = action_cls(episode_id=rec.episode_id, step=t, **hands)
        if specs:
            msgs[MC.TOPIC] = next(columns)
        yield msgs


# -- a batch at once, as byte columns --------------------------------------------------------
@lru_cache(maxsize=1)
def _constants() -> dict[str, bytes]:
    """The constant parts of the messages, serialized by the official classes (a message
    with only some fields set serializes to exactly those fields, in number order)."""
    c = _classes()
    ident = _identity(c)
    out = {
        # PointCloud fields 2-5 (frame_id, pose, point_stride, fields)
        "cloud_mid": c["PointCloud"](frame_id=FRAME, pose=ident, point_stride=POINT_STRIDE,
                                     fields=_fields(c)).SerializeToString(),
        # SceneEntity fields 2-4 (frame_id, id, lifetime)
        "rope_mid": _entity(c, None, "rope").SerializeToString(),
        "grasps_mid": _entity(c, None, "grasps").SerializeToString(),
        # LinePrimitive fields 1-3 (type LINE_STRIP = 0, the default: not written), and 6
        "line_head": c["LinePrimitive"](type=0, pose=ident,
                                        thickness=LINE_THICKNESS).SerializeToString(),
        "line_color": c["LinePrimitive"](color=_color(c, ROPE_COLOR)).SerializeToString(),
        # FrameTransform fields 2-5
        "tf_rest": c["FrameTransform"](parent_frame_id=ROOT_FRAME, child_frame_id=FRAME,
                                       translation=c["Vector3"](),
                                       rotation=c["Quaternion"](w=1.0)).SerializeToString(),
        # SpherePrimitive: pose.orientation (Pose field 2); fields 2-3 (size, colour)
        "identity_orientation": c["Pose"](orientation=c["Quaternion"](w=1.0))
        .SerializeToString(),
    }
    for hand in HANDS:
        color = _color(c, HAND_COLORS[hand])
        out[f"sphere_tail_{hand}"] = c["SpherePrimitive"](
            size=c["Vector3"](x=SPHERE_SIZE, y=SPHERE_SIZE, z=SPHERE_SIZE),
            color=color).SerializeToString()
        out[f"arrow_color_{hand}"] = c["ArrowPrimitive"](color=color).SerializeToString()
    return out


def _timestamp(sec: np.ndarray, nsec: np.ndarray) -> P.Msg:
    """google.protobuf.Timestamp {seconds = 1, nanos = 2}."""
    return [P.const(P.tag(1, P.VARINT)), P.varint(sec), P.const(P.tag(2, P.VARINT)),
            P.varint(nsec)]


def _d(field: int) -> bytes:
    return P.tag(field, P.I64)


def _position(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> list[bytes | np.ndarray]:
    """Pose.position = Vector3 {x, y, z} (pieces of a fixed record)."""
    return [P.tag(1, P.LEN) + bytes([27]), _d(1), x, _d(2), y, _d(3), z]


def encode_rows(rows: dict[str, np.ndarray], n_seg: int, log: np.ndarray, ids: list[int],
                per_episode: dict[str, list[bytes]], counts: list[int],
                extra: Sequence[P.Msg] = ()) -> tuple[memoryview, np.ndarray]:
    """Every message record of a batch, state after state in `ORDER` and then the `extra`
    messages (one on every state, channels `ids[5:]`: `/rope/columns`): the bytes and
    (rows, 5 + extras) record sizes (0 where a state has no such message). `rows` as
    `mcap_shard._rows`; `per_episode` the source, rope_id and recipe_id of each episode and
    `counts` its states."""
    from dlo_data.store.mcap_file import MSG_HEADER_BYTES, message_headers

    k = _constants()
    n = len(log)
    step = rows["step"]
    log = log.astype(np.uint64)
    sec, nsec = (a.astype(np.int64) for a in np.divmod(log, np.uint64(1_000_000_000)))
    stamp = P.field(1, _timestamp(sec, nsec), n)
    pts = rows["states"]

    # the line strip's points, which are also the point cloud's data (the same bytes twice,
    # close together: zstd stores them once)
    strip = strip_points(pts)
    vertex = P.record(n * n_seg, [P.tag(5, P.LEN) + bytes([27]), _d(1), strip[..., 0].ravel(),
                                  _d(2), strip[..., 1].ravel(), _d(3), strip[..., 2].ravel()])
    vertex = vertex.reshape(n, -1)

    # /rope/points: foxglove.PointCloud
    points: P.Msg = [*stamp, P.const(k["cloud_mid"]),
                     P.const(P.tag(6, P.LEN) + P._varint_bytes(vertex.shape[1])),
                     P.block(vertex)]

    # /rope/scene: foxglove.SceneUpdate {entities = 2: [rope, grasps]}
    line: P.Msg = [P.const(k["line_head"]), P.block(vertex), P.const(k["line_color"])]
    where: P.Msg = []
    for key, value in (("episode_id", rows["episode"]), ("step", step)):
        kv = [P.const(P.tag(1, P.LEN) + P._varint_bytes(len(key)) + key.encode()
                      + P.tag(2, P.LEN)), P.decimals(value)]
        where += P.field(6, kv, n)
    rope = [*stamp, P.const(k["rope_mid"]), *where, *P.field(11, line, n)]
    grasps: P.Msg = [*stamp, P.const(k["grasps_mid"])]
    on = _marker_on(rows["active"], rows["index"], n_seg) & rows["has_action"][:, None]
    arrows, spheres = [], []
    for h, hand in enumerate(HANDS):
        p = pts[np.arange(n), np.clip(rows["index"][:, h], 0, n_seg - 1)].astype(np.float64)
        pos = _position(p[:, 0], p[:, 1], p[:, 2])
        qz, qw, shaft, head = drawn_arrow_values(rows["delta"][:, h])
        orient: list[bytes | np.ndarray] = [P.tag(2, P.LEN) + bytes([18]), _d(3), qz, _d(4), qw]
        pose = P.tag(1, P.LEN) + bytes([29 + 20])
        arrow = P.record(n, [pose, *pos, *orient, _d(2), shaft,
                             _d(3) + np.float64(SHAFT_DIAMETER).tobytes(), _d(4), head,
                             _d(5) + np.float64(HEAD_DIAMETER).tobytes()])
        arrow_msg = [P.block(arrow), P.const(k[f"arrow_color_{hand}"])]
        arrows += P.only(P.field(7, arrow_msg, n), on[:, h])
        ident = k["identity_orientation"]
        sphere = P.record(n, [P.tag(1, P.LEN) + bytes([29 + len(ident)]), *pos, ident])
        sphere_msg = [P.block(sphere), P.const(k[f"sphere_tail_{hand}"])]
        spheres += P.only(P.field(9, sphere_msg, n), on[:, h])
    grasps += arrows + spheres
    scene = P.field(2, rope, n) + P.field(2, grasps, n)

    # /rope/state: dlo_data.RopeState
    ep_rows = np.repeat(np.arange(len(counts)), counts)
    strs = [P.rows_of(P.texts(per_episode[key]), ep_rows)
            for key in ("source", "rope_id", "recipe_id")]
    state: P.Msg = [P.const(P.tag(1, P.VARINT)), P.varint(rows["episode"]),
                    P.const(P.tag(2, P.VARINT)), P.varint(step)]
    for f, s in zip((3, 4, 5), strs):
        state += [P.const(P.tag(f, P.LEN)), s]
    state += [P.block(P.record(n, [_d(6), rows["timestamp"].astype(np.float64),
                                   P.tag(7, P.VARINT)])),
              P.varint(np.full(n, n_seg, np.int64))]

    # /tf: foxglove.FrameTransform, on each episode's first state
    tf = [*stamp, P.const(k["tf_rest"])]

    # /rope/action: dlo_data.BimanualAction, on every state but an episode's last
    action: P.Msg = [P.const(P.tag(1, P.VARINT)), P.varint(rows["episode"]),
                     P.const(P.tag(2, P.VARINT)), P.varint(step)]
    for h in range(len(HANDS)):
        d = rows["delta"][:, h].astype(np.float64)
        hand_msg = [P.block(P.record(n, [P.tag(1, P.VARINT), rows["active"][:, h].astype(
                        np.uint8), P.tag(2, P.VARINT)])),
                    P.varint(rows["index"][:, h]),
                    P.block(P.record(n, [P.tag(3, P.LEN) + bytes([16]), d[:, 0], d[:, 1]]))]
        action += P.field(3 + h, hand_msg, n)

    present = [np.ones(n, bool), np.ones(n, bool), np.ones(n, bool), step == 0,
               rows["has_action"], *(np.ones(n, bool) for _ in extra)]
    messages = []
    for j, msg in enumerate((points, scene, state, tf, action, *extra)):
        size = P.length(msg, n)
        header = P.block(message_headers(ids[j], size, step, log))
        messages.append(P.only([header, *msg], present[j]))
    flat, sizes = P.assemble(messages, n)
    assert (sizes[:, :3] > MSG_HEADER_BYTES).all()
    return flat, sizes


# -- reading for checks ----------------------------------------------------------------------
_NUMERIC = {7: "<f4", 8: "<f8"}  # foxglove.NumericType FLOAT32, FLOAT64


def _layout(cloud: Any) -> tuple[int, tuple[tuple[int, int], ...]]:
    """(stride, ((offset, type) of x, y, z)) of a decoded foxglove.PointCloud; ValueError
    unless it has x, y, z fields of FLOAT32 or FLOAT64 inside a non-zero stride."""
    by_name = {f.name: f for f in cloud.fields}
    if not {"x", "y", "z"} <= by_name.keys() or cloud.point_stride == 0:
        raise ValueError("point cloud without x, y, z fields")
    stride = int(cloud.point_stride)
    xyz = tuple((int(by_name[c].offset), int(by_name[c].type)) for c in "xyz")
    for offset, kind in xyz:
        if kind not in _NUMERIC:
            raise ValueError("point cloud field of a type other than FLOAT32/FLOAT64")
        if offset + int(_NUMERIC[kind][-1]) > stride:
            raise ValueError(f"point cloud field at {offset} outside its {stride}-byte stride")
    return stride, xyz


def _decode(data: bytes, layout: tuple[int, tuple[tuple[int, int], ...]]) -> np.ndarray:
    """(points, 3) float32 of point cloud bytes (one cloud or several joined) of `layout`.
    FLOAT64 coordinates must be float32 values exactly (the twin holds the float32 state):
    ValueError otherwise."""
    stride, xyz = layout
    if len(data) % stride:
        raise ValueError(f"point cloud data of {len(data)} bytes, stride {stride}")
    if xyz == ((0, 7), (4, 7), (8, 7)) and stride == 12:
        return np.frombuffer(data, "<f4").reshape(-1, 3)
    dt = np.dtype({"names": list("xyz"), "formats": [_NUMERIC[k] for _, k in xyz],
                   "offsets": [o for o, _ in xyz], "itemsize": stride})
    rec = np.frombuffer(data, dt)
    out = np.empty((len(rec), 3), np.float32)
    for i, c in enumerate("xyz"):
        col = rec[c]
        out[:, i] = col
        if col.dtype == np.float64 and not np.array_equal(
                out[:, i].astype(np.float64), col, equal_nan=True):
            raise ValueError(f"point cloud {c} value that is not a float32")
    return out


def cloud_points(cloud: Any) -> np.ndarray:
    """(N, 3) float32 x/y/z of a decoded foxglove.PointCloud (x, y, z fields of FLOAT32 or
    FLOAT64, float32 values exactly, at any offsets and stride); ValueError for anything
    else."""
    return _decode(cloud.data, _layout(cloud))


def iter_state_batches(stream: Any, summary: Any, gather: Any = None
                       ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(episode ids, steps, points (k, N, 3) float32) of a protobuf twin, chunk by chunk in
    file order (CRCs checked): `/rope/points` paired with the `/rope/state` message of the
    same log time (which names the episode and step), both decoded with the classes built
    from the file's own schemas. Only those two topics are read, through each chunk's message
    indexes (a scan of the chunk's records where it has none). A point cloud whose state is in
    a later chunk waits for it.

    `gather` (an `mcap_columns.Gathered`): the `/rope/columns` messages of the same chunks
    are collected into it on the way (marked complete after the last chunk), so a check of
    that topic does not decompress the file a second time.
    """
    from dlo_data.store.mcap_columns import TOPIC as COLUMNS
    from dlo_data.store.mcap_file import chunk_messages, indexed_messages, iter_indexed_chunks
    from dlo_data.store.proto_schemas import message_class

    by_topic = {c.topic: c for c in summary.channels.values()}
    if "/rope/points" not in by_topic or "/rope/state" not in by_topic:
        raise ValueError("no /rope/points or /rope/state channel")
    pc, st = by_topic["/rope/points"], by_topic["/rope/state"]
    classes = []
    for ch in (pc, st):
        schema = summary.schemas[ch.schema_id]
        if schema.encoding != "protobuf":
            raise ValueError(f"{ch.topic}: schema encoding {schema.encoding!r}")
        classes.append(message_class(schema.name, schema.data))
    cloud_cls, state_cls = classes
    cols = by_topic.get(COLUMNS) if gather is not None else None
    if cols is not None and cols.message_encoding == "protobuf":
        schema = summary.schemas[cols.schema_id]
        gather.schema_name, gather.schema_data = schema.name, schema.data
    else:
        cols = None
    where: dict[int, tuple[int, int]] = {}  # log time -> (episode, step), not yet paired
    waiting: dict[int, np.ndarray] = {}  # log time -> points, not yet paired
    layout: list = []  # (fields, layout) of the clouds seen last
    for ci, data in iter_indexed_chunks(stream, summary):
        if cols is not None:
            got_cols = indexed_messages(stream, ci, data, cols.id)
            gather.raw += (got_cols[1] if got_cols is not None else
                           [m for _c, _t, m in chunk_messages(data, {cols.id})])
        found = [indexed_messages(stream, ci, data, ch.id) for ch in (pc, st)]
        if found[0] is None or found[1] is None:
            scanned: dict[int, tuple[list[int], list[bytes]]] = {pc.id: ([], []), st.id: ([], [])}
            for channel, log_time, msg in chunk_messages(data, {pc.id, st.id}):
                scanned[channel][0].append(log_time)
                scanned[channel][1].append(msg)
            found = [(np.array(scanned[c][0], np.uint64), scanned[c][1]) for c in (pc.id, st.id)]
        (t_pc, m_pc), (t_st, m_st) = found  # type: ignore[misc]
        if not m_pc and not m_st:
            continue
        states = [state_cls.FromString(m) for m in m_st]
        keys = [(int(s.episode_id), int(s.step)) for s in states]
        plain = _same_layout_clouds(m_pc, cloud_cls)
        trivial = (len(t_pc) == len(t_st) and np.array_equal(t_pc, t_st) and not where
                   and not waiting)  # our files: one of each per state, in order
        if trivial and plain is not None and keys:
            e, st_ = (np.array(c, np.int64) for c in zip(*keys))
            yield e, st_, plain
            continue
        clouds = (list(plain) if plain is not None else
                  _clouds([cloud_cls.FromString(m) for m in m_pc], layout))
        if trivial:
            got = [(*k, p) for k, p in zip(keys, clouds)]
        else:
            got = []
            for t, k in zip(t_st.tolist(), keys):
                if t in waiting:
                    got.append((*k, waiting.pop(t)))
                else:
                    where[t] = k
            for t, p in zip(t_pc.tolist(), clouds):
                if t in where:
                    got.append((*where.pop(t), p))
                else:
                    waiting[t] = p
        if got:
            yield _stacked(got)
    if waiting:
        raise ValueError(f"{len(waiting)} point clouds without a /rope/state message")
    if cols is not None:
        gather.complete = True


def _same_layout_clouds(raw: list[bytes], cloud_cls: Any) -> np.ndarray | None:
    """(k, N, 3) float32 of point cloud messages that differ only in their timestamp and data
    (as this module writes them), or None for anything else (then each is decoded alone).

    The first is decoded (upb); the others must be its bytes but for a timestamp field of
    the same length first (field 1, `0a <len> ...`) and the data last (field 6, the same
    length): then they parse to its fields, and the data is read straight out of the message
    bytes, all clouds at once (no message object and no copy of its data per cloud).
    The timestamps on this path are not decoded (nothing checks them)."""
    if not raw:
        return None
    first = cloud_cls.FromString(raw[0])
    size, data = len(raw[0]), first.data
    head = raw[0][:2]
    if (not data or head[0] != 0x0A or head[1] >= 0x80 or raw[0][size - len(data):] != data
            or any(len(m) != size for m in raw)):
        return None
    p, q = 2 + head[1], size - len(data)  # the timestamp field's end, the data's start
    middle = raw[0][p:q]
    data_tag = P.tag(6, P.LEN) + P._varint_bytes(len(data))
    if not middle.endswith(data_tag):
        return None
    try:  # whole fields up to the data's tag: the data is the last field, at q
        cloud_cls.FromString(raw[0][:p] + middle[:-len(data_tag)])
    except Exception:  # noqa: BLE001 - protobuf's DecodeError or upb's: not this layout
        return None
    if any(m[:2] != head or m[p:q] != middle for m in raw):
        return None
    try:
        shape = _layout(first)
    except ValueError:
        return None
    pts = _decode(b"".join([m[q:] for m in raw]), shape)
    return pts.reshape(len(raw), -1, 3)


def _clouds(clouds: list, layout: list) -> list[np.ndarray]:
    """The points of decoded point clouds. Clouds of one layout (the fields compared with the
    first cloud's, in upb) and one size, as this module writes them, are decoded at once as
    views of one array; others one by one (`cloud_points`)."""
    if not clouds:
        return []
    if not layout or clouds[0].fields != layout[0][0]:
        layout[:] = [(clouds[0].fields, _layout(clouds[0]))]
    fields, shape = layout[0]
    datas = [c.data for c in clouds]
    if (all(c.point_stride == shape[0] and c.fields == fields for c in clouds)
            and len({len(d) for d in datas}) == 1):
        flat = _decode(b"".join(datas), shape)
        return list(flat.reshape(len(datas), -1, 3))
    return [cloud_points(c) for c in clouds]


def _stacked(got: list[tuple[int, int, np.ndarray]]
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = np.array([g[0] for g in got], np.int64)
    s = np.array([g[1] for g in got], np.int64)
    pts = [g[2] for g in got]
    if len({p.shape for p in pts}) == 1:
        return e, s, np.stack(pts)
    out = np.empty(len(pts), dtype=object)  # mixed sizes: one array per state
    out[:] = pts
    return e, s, out
