"""The MCAP twin in protobuf (issue 34), read back with the official readers only.

The file is read by `mcap.reader` (CRCs validated) with `mcap_protobuf`'s decoder, which builds
the message classes from the schemas the file carries; each message must equal, field for
field, the one `mcap_proto.reference_messages` builds with the official classes of
`foxglove_schemas_protobuf` (and ours). The schemas must be Foxglove's own descriptors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlo_data.records import EpisodeRecord
from dlo_data.store import mcap_columns as MC
from dlo_data.store import mcap_proto as MP
from dlo_data.store import mcap_shard as M
from dlo_data.synthetic import random_episode

mcap_reader = pytest.importorskip("mcap.reader")
decoder = pytest.importorskip("mcap_protobuf.decoder")
pytest.importorskip("foxglove_schemas_protobuf")


def _decoded(path: Path) -> list:
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f, validate_crcs=True,
                                         decoder_factories=[decoder.DecoderFactory()])
        return [(schema, ch, msg, dec) for schema, ch, msg, dec in
                reader.iter_decoded_messages(log_time_order=False)]


def _canonical(msg) -> bytes:
    return msg.SerializeToString(deterministic=True)


def _expected(recs: list[EpisodeRecord], starts=None) -> list[tuple[str, int, int, bytes]]:
    out = []
    for rec in recs:
        e = rec.episode_id
        log = (M._log_times(rec, float(starts[e]), None) if starts is not None else
               M._log_times(rec, M.episode_start_s(e), M.EPISODE_SLOT_S - M.EPISODE_GAP_S))
        for t, msgs in enumerate(MP.reference_messages(rec, log)):
            for topic in (*MP.ORDER, MC.TOPIC):
                if topic in msgs:
                    out.append((topic, int(log[t]), t, _canonical(msgs[topic])))
    return out


def _odd_episodes() -> list[EpisodeRecord]:
    """Varied layouts: long episodes (steps >= 128: 2-byte varints), large ids, both hands,
    no hands, a grasp index out of range, odd timestamps, a far coordinate, NaN."""
    recs = [random_episode(e, t, seed=5) for e, t in ((0, 3), (1, 140), (200, 5), (70000, 2))]
    r = recs[2]
    r.active[:] = True
    r.index[1, 0] = 99  # no such segment: no marker, the action keeps it
    r.states[2, 4] = [1234.5, -0.25, 3e-9]
    r.states[3, 0, 0] = np.nan
    ts = np.cumsum(np.random.default_rng(0).uniform(0.001, 3.0, r.states.shape[0]))
    recs[2] = EpisodeRecord.from_actions(r.episode_id, r.states, r.active, r.index, r.delta,
                                         source="real", rope_id="rope-é", recipe_id="",
                                         timestamps=ts)
    recs[3].active[:] = False
    return recs


@pytest.mark.parametrize("packed", [False, True])
def test_messages_decode_to_the_reference(tmp_path: Path, packed: bool) -> None:
    recs = _odd_episodes()
    starts = M.packed_starts(recs, 12345.678)[0] if packed else None
    path = tmp_path / "a.mcap"
    M.write_mcap_shard(recs, path, starts)
    got = [(ch.topic, msg.log_time, msg.sequence, _canonical(dec))
           for _s, ch, msg, dec in _decoded(path)]
    want = _expected(recs, starts)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g == w


def test_schemas_are_foxglove_own(tmp_path: Path) -> None:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from google.protobuf import descriptor_pb2

    path = tmp_path / "a.mcap"
    M.write_mcap_shard([random_episode(0, 4, seed=1)], path)
    with open(path, "rb") as f:
        summary = mcap_reader.make_reader(f, validate_crcs=True).get_summary()
    by_topic = {c.topic: (summary.schemas[c.schema_id], c) for c in summary.channels.values()}
    official = {"/rope/points": PointCloud, "/rope/scene": SceneUpdate, "/tf": FrameTransform}
    for topic, cls in official.items():
        schema, ch = by_topic[topic]
        assert (schema.name, schema.encoding, ch.message_encoding) == (
            cls.DESCRIPTOR.full_name, "protobuf", "protobuf")
        files = {fd.name: fd for fd in descriptor_pb2.FileDescriptorSet.FromString(
            schema.data).file}
        own = descriptor_pb2.FileDescriptorProto()
        cls.DESCRIPTOR.file.CopyToProto(own)
        assert files[own.name] == own
    for topic, name in (("/rope/state", "dlo_data.RopeState"),
                        ("/rope/action", "dlo_data.BimanualAction")):
        assert by_topic[topic][0].name == name and by_topic[topic][0].encoding == "protobuf"


def test_scene_draws_the_rope_and_the_grasps(tmp_path: Path) -> None:
    rec = random_episode(3, 6, seed=2)
    rec.active[0] = [True, False]
    rec.active[1] = [True, True]
    path = tmp_path / "a.mcap"
    M.write_mcap_shard([rec], path)
    scenes = [dec for _s, ch, _m, dec in _decoded(path) if ch.topic == "/rope/scene"]
    rope, grasps = scenes[1].entities
    assert (rope.id, rope.frame_id, grasps.id) == ("rope", "table", "grasps")
    assert {kv.key: kv.value for kv in rope.metadata} == {"episode_id": "3", "step": "1"}
    pts = np.array([[p.x, p.y, p.z] for p in rope.lines[0].points])
    np.testing.assert_array_equal(pts, rec.states[1].astype(np.float64))  # exact
    assert len(grasps.spheres) == len(grasps.arrows) == 2
    i = int(rec.index[1, 1])
    s = grasps.spheres[1].pose.position
    assert (s.x, s.y, s.z) == tuple(float(v) for v in rec.states[1, i])
    assert len(scenes[0].entities[1].spheres) == 1 and not scenes[-1].entities[1].spheres


def test_point_cloud_bytes_are_the_line_strip_points(tmp_path: Path) -> None:
    """The cloud's data is the line strip's serialized points (stored once by zstd): its
    FLOAT64 x/y/z fields at offsets 3, 12, 21 of each 29-byte point are the exact state."""
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive

    rec = random_episode(1, 5, seed=4)
    rec.states[2, 3] = [0.0, -0.0, 1234.5]  # zeros are written, not left out
    path = tmp_path / "a.mcap"
    M.write_mcap_shard([rec], path)
    got = _decoded(path)
    clouds = [dec for _s, ch, _m, dec in got if ch.topic == "/rope/points"]
    scenes = [dec for _s, ch, _m, dec in got if ch.topic == "/rope/scene"]
    for t, (cloud, scene) in enumerate(zip(clouds, scenes)):
        assert cloud.point_stride == 29 and len(cloud.data) == 29 * rec.states.shape[1]
        assert [(f.name, f.offset, f.type) for f in cloud.fields] == [
            ("x", 3, 8), ("y", 12, 8), ("z", 21, 8)]
        line = LinePrimitive.FromString(cloud.data)  # the bytes parse as LinePrimitive.points
        assert ([(p.x, p.y, p.z) for p in line.points]
                == [(p.x, p.y, p.z) for p in scene.entities[0].lines[0].points])
        np.testing.assert_array_equal(MP.cloud_points(cloud), rec.states[t])
        xyz = np.frombuffer(cloud.data, np.uint8).reshape(-1, 29)
        np.testing.assert_array_equal(xyz[:, 3:11].copy().view("<f8")[:, 0],
                                      rec.states[t, :, 0].astype(np.float64))


def test_a_cloud_of_other_doubles_is_refused() -> None:
    """FLOAT64 coordinates that are not float32 values are not the float32 state."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    fields = [PackedElementField(name=c, offset=8 * i, type=8) for i, c in enumerate("xyz")]
    ok = PointCloud(point_stride=24, fields=fields,
                    data=np.array([[0.5, -1.25, 3.0]], "<f8").tobytes())
    np.testing.assert_array_equal(MP.cloud_points(ok), [[0.5, -1.25, 3.0]])
    bad = PointCloud(point_stride=24, fields=fields,
                     data=np.array([[0.1, 0.0, 0.0]], "<f8").tobytes())
    with pytest.raises(ValueError, match="not a float32"):
        MP.cloud_points(bad)
    short = PointCloud(point_stride=16, fields=fields, data=bytes(32))
    with pytest.raises(ValueError, match="outside"):
        MP.cloud_points(short)


def test_checks_read_the_states_back(tmp_path: Path) -> None:
    recs = _odd_episodes()
    path = tmp_path / "a.mcap"
    M.write_mcap_shard(recs, path)
    by_id = {r.episode_id: r for r in recs}
    n = 0
    for e, st, pts in M.iter_mcap_state_batches(path):
        for i in range(len(e)):
            np.testing.assert_array_equal(pts[i], by_id[int(e[i])].states[int(st[i])])
            n += 1
    assert n == sum(r.states.shape[0] for r in recs)


def test_encoding_choice_is_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="one of protobuf, json"):
        M.write_mcap_shard([random_episode(0, 2)], tmp_path / "a.mcap", encoding="cbor")


def test_same_file_for_any_thread_count(tmp_path: Path) -> None:
    recs = [random_episode(e, 56, seed=0) for e in range(80)]
    M.write_mcap_shard(recs, tmp_path / "one.mcap", workers=1)
    M.write_mcap_shard(recs, tmp_path / "four.mcap", workers=4)
    assert (tmp_path / "one.mcap").read_bytes() == (tmp_path / "four.mcap").read_bytes()


@pytest.mark.parametrize("message_indexes", [True, False])
def test_checks_read_other_writers_files(tmp_path: Path, message_indexes: bool) -> None:
    """A protobuf twin from the `mcap` library's Writer: small chunks (a state's point cloud
    and its /rope/state in different chunks), the state written first every other time, with
    or without message indexes (then each chunk's records are scanned)."""
    from mcap.writer import IndexType, Writer

    from dlo_data.store.proto_schemas import topics

    recs = [random_episode(e, 9, seed=3) for e in range(4)]
    path = tmp_path / "other.mcap"
    index = IndexType.ALL if message_indexes else IndexType.CHUNK | IndexType.METADATA
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=3000, index_types=index)
        w.start()
        ids = {}
        for topic, (name, fds) in topics().items():
            sid = w.register_schema(name=name, encoding="protobuf", data=fds)
            ids[topic] = w.register_channel(topic, message_encoding="protobuf", schema_id=sid)
        for rec in recs:
            log = M._log_times(rec, M.episode_start_s(rec.episode_id), 3599.0)
            for t, msgs in enumerate(MP.reference_messages(rec, log)):
                order = ["/rope/state", "/rope/points"] if t % 2 else ["/rope/points",
                                                                      "/rope/state"]
                for topic in order:
                    w.add_message(ids[topic], log_time=int(log[t]), publish_time=int(log[t]),
                                  data=msgs[topic].SerializeToString(), sequence=t)
        w.finish()
    by_id = {r.episode_id: r for r in recs}
    seen = set()
    for e, st, pts in M.iter_mcap_state_batches(path):
        for i in range(len(e)):
            np.testing.assert_array_equal(pts[i], by_id[int(e[i])].states[int(st[i])])
            seen.add((int(e[i]), int(st[i])))
    assert len(seen) == sum(r.states.shape[0] for r in recs)


def test_a_wrong_message_index_is_a_corrupt_file(tmp_path: Path) -> None:
    from dlo_data.errors import DatasetCorruptError
    from dlo_data.store.mcap_file import MSG_HEADER_BYTES

    path = tmp_path / "a.mcap"
    M.write_mcap_shard([random_episode(0, 4, seed=1)], path)
    raw = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = mcap_reader.make_reader(f).get_summary()
    points = next(c.id for c in summary.channels.values() if c.topic == "/rope/points")
    at = summary.chunk_indexes[0].message_index_offsets[points]
    raw[at + 15 + 8] += MSG_HEADER_BYTES  # the first point cloud's offset, into its data
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetCorruptError, match="message index"):
        list(M.iter_mcap_state_batches(path))


def test_clouds_of_other_layouts_in_one_chunk_read_back(tmp_path: Path) -> None:
    """Point clouds of mixed layouts in one chunk (float32 stride 12, ours, the data field
    written first), written by the `mcap` library's Writer: each reads back as its state."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from mcap.writer import Writer

    from dlo_data.store import proto_columns as P
    from dlo_data.store.proto_schemas import topics

    rec = random_episode(5, 8, seed=6)
    log = M._log_times(rec, M.episode_start_s(5), 3599.0)
    f32 = [PackedElementField(name=c, offset=4 * i, type=7) for i, c in enumerate("xyz")]
    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20)
        w.start()
        ids = {}
        for topic, (name, fds) in topics().items():
            sid = w.register_schema(name=name, encoding="protobuf", data=fds)
            ids[topic] = w.register_channel(topic, message_encoding="protobuf", schema_id=sid)
        for t, msgs in enumerate(MP.reference_messages(rec, log)):
            cloud = msgs["/rope/points"]
            if t % 3 == 1:  # float32 x/y/z, stride 12
                cloud = PointCloud(timestamp=cloud.timestamp, frame_id=cloud.frame_id,
                                   point_stride=12, fields=f32,
                                   data=rec.states[t].astype("<f4").tobytes())
            raw = cloud.SerializeToString()
            if t % 3 == 2:  # the same cloud, its data field first (valid protobuf)
                data = P.tag(6, P.LEN) + P._varint_bytes(len(cloud.data)) + cloud.data
                rest = PointCloud()
                rest.CopyFrom(cloud)
                rest.ClearField("data")
                raw = data + rest.SerializeToString()
                assert PointCloud.FromString(raw) == cloud
            for topic, body in (("/rope/points", raw),
                                ("/rope/state", msgs["/rope/state"].SerializeToString())):
                w.add_message(ids[topic], log_time=int(log[t]), publish_time=int(log[t]),
                              data=body, sequence=t)
        w.finish()
    got = {}
    for e, st, pts in M.iter_mcap_state_batches(path):
        for i in range(len(e)):
            got[(int(e[i]), int(st[i]))] = pts[i]
    assert sorted(got) == [(5, t) for t in range(rec.states.shape[0])]
    for (_, t), p in got.items():
        np.testing.assert_array_equal(p, rec.states[t])


def _typed_table():
    """Rows with a column of every carried type: scalars with nulls (absent), NaN, negative
    and large integers, strings (empty, non-ASCII), vectors of floats, ints and bools."""
    import pyarrow as pa

    from dlo_data.schema import FieldSpec

    def spec(name, type_, shape=(), scope="diagnostic"):
        return FieldSpec(name=name, type=type_, shape=shape, scope=scope, unit=None,
                         description="")

    specs = (spec("f32", "float32"), spec("f64", "float64"), spec("i16", "int16"),
             spec("i64", "int64"), spec("flag", "bool"), spec("label", "string", (), "quality"),
             spec("v32", "float32", (3,)), spec("vi", "int32", (2,)), spec("vb", "bool", (2,)))
    n = 7
    table = pa.table({
        "episode_id": pa.array([3] * 4 + [70000] * 3, pa.int64()),
        "step": pa.array([0, 1, 2, 3, 0, 1, 2], pa.int32()),
        "f32": pa.array([0.5, None, float("nan"), 0.0, -1e30, 3.25, None], pa.float32()),
        "f64": pa.array([1 / 3, None, 0.0, -0.0, 1e300, 2.0, 5.0], pa.float64()),
        "i16": pa.array([-1, 0, None, 32767, -32768, 7, 1], pa.int16()),
        "i64": pa.array([2**62, -(2**62), 0, None, 1, 2, 3], pa.int64()),
        "flag": pa.array([True, False, None, True, False, True, None], pa.bool_()),
        "label": pa.array(["ok", "", None, "rope-é", "x" * 300, "b", None], pa.string()),
        "v32": pa.FixedSizeListArray.from_arrays(
            pa.array(np.arange(3 * n, dtype=np.float32) - 4.5), 3),
        "vi": pa.FixedSizeListArray.from_arrays(
            pa.array(np.arange(2 * n, dtype=np.int32) * 1000 - 6000), 2),
        "vb": pa.FixedSizeListArray.from_arrays(pa.array(np.arange(2 * n) % 3 == 0), 2),
    })
    return table, specs


def test_columns_messages_of_every_type_decode_to_the_reference() -> None:
    """The byte columns of `mcap_columns.encode` are the messages the official class builds
    field by field from pyarrow's own values, for every type, null and edge value."""
    from dlo_data.store import proto_columns as P

    table, specs = _typed_table()
    cls = MC.message_class(specs)
    values = MC.table_values(table, specs)
    msg = MC.encode(table.column("episode_id").to_numpy().astype(np.int64),
                    table.column("step").to_numpy().astype(np.int64), values, specs)
    flat, sizes = P.assemble([msg], table.num_rows)
    raw = bytes(flat)
    ends = np.cumsum(sizes[:, 0])
    got = [cls.FromString(raw[a:b]) for a, b in zip(np.r_[0, ends[:-1]], ends)]
    want = list(MC.reference_messages(table, specs))
    assert [_canonical(g) for g in got] == [_canonical(w) for w in want]
    assert not got[1].HasField("f32") and got[2].HasField("f32") and np.isnan(got[2].f32)
    assert got[3].HasField("f64") and got[3].f64 == 0.0 and not got[2].HasField("label")
    assert got[1].HasField("label") and got[1].label == ""  # empty, not absent
    assert list(got[6].vi) == [6000, 7000] and got[4].i16 == -32768
    assert "optional float f32 = 3;" in MC.proto_text(specs)


def test_columns_topic_reads_back_with_the_official_reader(tmp_path: Path) -> None:
    """`/rope/columns` of a written twin, decoded by `mcap.reader` + `mcap_protobuf` from the
    file's own schema: one message per state after its /rope/action, the diagnostics as the
    records hold them (a transition's value, none on the last state)."""
    recs = [random_episode(e, 5, seed=1) for e in range(3)]
    path = tmp_path / "a.mcap"
    M.write_mcap_shard(recs, path)
    got = [(ch.topic, msg.log_time, dec) for _s, ch, msg, dec in _decoded(path)]
    cols = [(t, d) for topic, t, d in got if topic == MC.TOPIC]
    assert len(cols) == sum(r.states.shape[0] for r in recs)
    assert [topic for topic, _, _ in got[:6]] == [*MP.ORDER, MC.TOPIC]
    for _, d in cols:
        rec = recs[d.episode_id]
        if d.step < rec.n_transitions:
            assert d.settle_time == rec.diagnostics["settle_time"][d.step]  # exact float32
            assert d.HasField("settle_timed_out")
        else:
            assert not d.HasField("settle_time")
        assert not d.HasField("max_motion")  # the records have none
        assert list(d.left_release_pos) == [0.0, 0.0, 0.0]  # a vector: stored zeros
    with open(path, "rb") as f:
        summary = mcap_reader.make_reader(f).get_summary()
    (schema,) = [summary.schemas[c.schema_id] for c in summary.channels.values()
                 if c.topic == MC.TOPIC]
    assert (schema.name, schema.encoding) == (MC.MESSAGE, "protobuf")


def test_json_twins_have_no_columns_topic(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    M.write_mcap_shard([random_episode(0, 3)], path, encoding="json")
    assert MC.read_columns(path) is None
    assert MC.column_disagreements(path, __import__("pyarrow").table({})) == []


def test_column_disagreements_finds_what_differs(tmp_path: Path) -> None:
    from dlo_data.store.arrow_table import records_to_table

    recs = [random_episode(e, 4, seed=2) for e in range(2)]
    table = records_to_table(recs)
    path = tmp_path / "a.mcap"
    M.write_mcap_shard(recs, path, table=table)
    assert MC.column_disagreements(path, table) == []
    st = table.column("settle_time").to_pylist()
    st[1] = st[1] + 1.0  # a value
    st[2] = None  # present in MCAP only
    other = table.set_column(table.schema.get_field_index("settle_time"), "settle_time",
                             __import__("pyarrow").array(st, __import__("pyarrow").float32()))
    found = MC.column_disagreements(path, other)
    assert [(e, s) for _, e, s in found] == [(0, 1), (0, 2)]
    assert all("'settle_time' differs" in why for why, _, _ in found)
    extra = records_to_table([*recs, random_episode(9, 2)])
    assert any("has no /rope/columns message" in why
               for why, _, _ in MC.column_disagreements(path, extra))
    with pytest.raises(ValueError, match="the table has"):
        M.write_mcap_shard(recs, tmp_path / "b.mcap", table=table.slice(1))


def test_column_check_compares_bytes_first(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                           ) -> None:
    """The writer's own messages equal the re-encoded Parquet rows byte for byte (over
    several re-encoding batches), so nothing is decoded; a changed byte or a message out of
    order is not the same bytes and goes to the value-by-value comparison."""
    from dlo_data.store.arrow_table import records_to_table

    recs = [random_episode(e, 9, seed=3) for e in range(5)]
    table = records_to_table(recs)
    path = tmp_path / "a.mcap"
    M.write_mcap_shard(recs, path, table=table)
    name, data, raw = MC._raw_messages(path)
    monkeypatch.setattr(MC, "_SAME_BATCH", 7)  # batch boundaries inside episodes
    assert MC._same_bytes(data, raw, table)
    flipped = [*raw]
    flipped[3] = flipped[3][:-1] + bytes([flipped[3][-1] ^ 1])
    assert not MC._same_bytes(data, flipped, table)
    assert not MC._same_bytes(data, [raw[1], raw[0], *raw[2:]], table)
    assert not MC._same_bytes(data, raw[:-1], table)

    def no_decode(*_a: object) -> None:
        raise AssertionError("decoded although the bytes agree")

    monkeypatch.setattr(MC, "_decode", no_decode)
    assert MC.column_disagreements(path, table) == []


def test_state_pass_gathers_the_columns_topic(tmp_path: Path) -> None:
    """validate's one pass over the chunks: the states and, on the way, `/rope/columns`
    exactly as the topic's own read finds it; a JSON twin gathers nothing."""
    from dlo_data.store.arrow_table import records_to_table

    recs = [random_episode(e, 6, seed=4) for e in range(3)]
    table = records_to_table(recs)
    path = tmp_path / "a.mcap"
    M.write_mcap_shard(recs, path, table=table)
    got = MC.Gathered()
    batches = list(M.iter_mcap_state_batches(path, got))
    assert sum(len(b[0]) for b in batches) == table.num_rows
    assert got.complete
    assert (got.schema_name, got.schema_data, got.raw) == MC._raw_messages(path)
    assert MC.column_disagreements(path, table, gathered=got) == []
    got.raw[0] = got.raw[0][:-1] + bytes([got.raw[0][-1] ^ 1])  # what was gathered is used
    assert MC.column_disagreements(path, table, gathered=got)
    json_path = tmp_path / "b.mcap"
    M.write_mcap_shard(recs, json_path, encoding="json")
    none = MC.Gathered()
    list(M.iter_mcap_state_batches(json_path, none))
    assert not none.complete and none.raw == []
