"""The MCAP twin's writer options side by side (issue 34): CPU, bytes, read back officially.

Same episodes, same messages (`dlo_data.store.mcap_proto.reference_messages` is the content):
  - json: dlo-data's JSON twin (numpy text columns), what every shard was before
  - foxglove-sdk: the Foxglove SDK's MCAP writer (`foxglove.open_mcap`, Rust core) with its own
    message classes (`foxglove.messages`) for the Foxglove topics and our two schemas as raw
    protobuf channels
  - mcap-protobuf-support: `mcap_protobuf.writer.Writer` with the official protobuf classes
    (`foxglove_schemas_protobuf`), one Python message object per message
  - dlo-data protobuf: the wire format written as numpy byte columns (`store/mcap_proto.py`)
    into our own chunk writer (`store/mcap_file.py`): the shipped writer
Anchor, in the same run: `write_parquet_shard` of the same episodes (the Parquet twin; "size vs
Parquet" is the issue's goal <= 1x). Every output is read back with `mcap.reader`
(validate_crcs=True) and, for protobuf, decoded with `mcap_protobuf`'s decoder: the message count
must match. CPU seconds are `time.process_time` (all threads), best of --repeats.

    python benchmarks/mcap_writers.py [--episodes 50] [--repeats 3] [--out /tmp/dlo-mcap-bench]
"""

from __future__ import annotations

import argparse
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.records import EpisodeRecord
from dlo_data.schema import HANDS
from dlo_data.store import mcap_proto as MP
from dlo_data.store import mcap_shard as M
from dlo_data.synthetic import random_episode


def _logs(recs: list[EpisodeRecord]) -> list[np.ndarray]:
    return [M._log_times(r, M.episode_start_s(r.episode_id),
                         M.EPISODE_SLOT_S - M.EPISODE_GAP_S) for r in recs]


def write_json(recs: list[EpisodeRecord], path: Path) -> None:
    M.write_mcap_shard(recs, path, encoding="json", workers=1)


def write_dlo_protobuf(recs: list[EpisodeRecord], path: Path) -> None:
    M.write_mcap_shard(recs, path, encoding="protobuf", workers=1)


def write_mcap_protobuf_support(recs: list[EpisodeRecord], path: Path) -> None:
    """mcap + mcap-protobuf-support: official classes, one object per message."""
    from mcap.writer import CompressionType
    from mcap_protobuf.writer import Writer

    with open(path, "wb") as f, Writer(f, compression=CompressionType.ZSTD,
                                        chunk_size=M.CHUNK_BYTES) as w:
        for rec, log in zip(recs, _logs(recs)):
            for t, msgs in enumerate(MP.reference_messages(rec, log)):
                for topic in MP.ORDER:
                    if topic in msgs:
                        w.write_message(topic, msgs[topic], log_time=int(log[t]),
                                        publish_time=int(log[t]), sequence=t)


def write_foxglove_sdk(recs: list[EpisodeRecord], path: Path) -> None:
    """The Foxglove SDK: its message classes and MCAP writer (zstd level 1, 1 MiB chunks)."""
    import foxglove
    from foxglove import messages as F
    from foxglove.channels import FrameTransformChannel, PointCloudChannel, SceneUpdateChannel
    from foxglove.mcap import MCAPWriteOptions

    from dlo_data.store.proto_schemas import rope_class, topics

    ctx = foxglove.Context()
    fds = topics()
    state_ch, action_ch = (foxglove.Channel(topic, schema=foxglove.Schema(
        name=fds[topic][0], encoding="protobuf", data=fds[topic][1]),
        message_encoding="protobuf", context=ctx) for topic in ("/rope/state", "/rope/action"))
    points_ch = PointCloudChannel("/rope/points", context=ctx)
    scene_ch = SceneUpdateChannel("/rope/scene", context=ctx)
    tf_ch = FrameTransformChannel("/tf", context=ctx)
    state_cls, action_cls, hand_cls = (rope_class(n) for n in
                                       ("RopeState", "BimanualAction", "HandAction"))
    ident = F.Pose(position=F.Vector3(x=0, y=0, z=0),
                   orientation=F.Quaternion(x=0, y=0, z=0, w=1))
    fields = [F.PackedElementField(name=n, offset=o,
                                   type=F.PackedElementFieldNumericType.Float64)
              for n, o in zip("xyz", MP.POINT_OFFSETS)]
    rope_color = F.Color(r=MP.ROPE_COLOR[0], g=MP.ROPE_COLOR[1], b=MP.ROPE_COLOR[2],
                         a=MP.ROPE_COLOR[3])
    hand_color = {h: F.Color(r=c[0], g=c[1], b=c[2], a=c[3]) for h, c in MP.HAND_COLORS.items()}
    opts = MCAPWriteOptions(compression_level=1, chunk_size=M.CHUNK_BYTES)
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx, writer_options=opts):
        for rec, log in zip(recs, _logs(recs)):
            ts = rec.timestamps_or_default()
            n_seg = rec.states.shape[1]
            for t in range(rec.states.shape[0]):
                t_ns = int(log[t])
                stamp = F.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
                pts = rec.states[t]
                points_ch.log(F.PointCloud(timestamp=stamp, frame_id=MP.FRAME, pose=ident,
                                           point_stride=MP.POINT_STRIDE, fields=fields,
                                           data=MP.point_bytes(pts)),
                              log_time=t_ns)
                strip = [F.Point3(x=x, y=y, z=z) for x, y, z in MP.strip_points(pts).tolist()]
                rope = F.SceneEntity(
                    timestamp=stamp, frame_id=MP.FRAME, id="rope",
                    lifetime=F.Duration(sec=0, nsec=0),
                    metadata=[F.KeyValuePair(key="episode_id", value=str(rec.episode_id)),
                              F.KeyValuePair(key="step", value=str(t))],
                    lines=[F.LinePrimitive(type=F.LinePrimitiveLineType.LineStrip, pose=ident,
                                           thickness=MP.LINE_THICKNESS, points=strip,
                                           color=rope_color)])
                arrows, spheres = [], []
                if t < rec.n_transitions:
                    for h, hand in enumerate(HANDS):
                        i = int(rec.index[t, h])
                        if not (rec.active[t, h] and 0 <= i < n_seg):
                            continue
                        x, y, z = np.asarray(pts[i], np.float64).tolist()
                        qz, qw, shaft, head = (
                            float(v) for v in MP.drawn_arrow_values(rec.delta[t, h]))
                        at = F.Vector3(x=x, y=y, z=z)
                        arrows.append(F.ArrowPrimitive(
                            pose=F.Pose(position=at, orientation=F.Quaternion(x=0, y=0, z=qz,
                                                                              w=qw)),
                            shaft_length=shaft, shaft_diameter=MP.SHAFT_DIAMETER,
                            head_length=head, head_diameter=MP.HEAD_DIAMETER,
                            color=hand_color[hand]))
                        spheres.append(F.SpherePrimitive(
                            pose=F.Pose(position=at, orientation=F.Quaternion(x=0, y=0, z=0,
                                                                              w=1)),
                            size=F.Vector3(x=MP.SPHERE_SIZE, y=MP.SPHERE_SIZE,
                                           z=MP.SPHERE_SIZE), color=hand_color[hand]))
                grasps = F.SceneEntity(timestamp=stamp, frame_id=MP.FRAME, id="grasps",
                                       lifetime=F.Duration(sec=0, nsec=0), arrows=arrows,
                                       spheres=spheres)
                scene_ch.log(F.SceneUpdate(entities=[rope, grasps]), log_time=t_ns)
                state_ch.log(state_cls(
                    episode_id=rec.episode_id, step=t, source=rec.source, rope_id=rec.rope_id,
                    recipe_id=rec.recipe_id, timestamp=float(ts[t]),
                    n_segments=n_seg).SerializeToString(), log_time=t_ns)
                if t == 0:
                    tf_ch.log(F.FrameTransform(
                        timestamp=stamp, parent_frame_id=MP.ROOT_FRAME, child_frame_id=MP.FRAME,
                        translation=F.Vector3(x=0, y=0, z=0),
                        rotation=F.Quaternion(x=0, y=0, z=0, w=1)), log_time=t_ns)
                if t < rec.n_transitions:
                    hands = {hand: hand_cls(active=bool(rec.active[t, h]),
                                            index=int(rec.index[t, h]),
                                            delta=[float(v) for v in rec.delta[t, h]])
                             for h, hand in enumerate(HANDS)}
                    action_ch.log(action_cls(episode_id=rec.episode_id, step=t,
                                             **hands).SerializeToString(), log_time=t_ns)


def read_back(path: Path) -> int:
    """Messages read by the official reader, CRCs checked, protobuf ones decoded."""
    import json

    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    n = 0
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for schema, ch, msg in reader.iter_messages(log_time_order=False):
            if ch.message_encoding == "json":
                json.loads(msg.data)
            else:
                if schema.id not in decoders:
                    decoders[schema.id] = factory.decoder_for(ch.message_encoding, schema)
                decoders[schema.id](msg.data)
            n += 1
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("/tmp/dlo-mcap-bench"))
    ap.add_argument("--skip", nargs="*", default=[], help="options to leave out")
    args = ap.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    recs = [random_episode(e, t=56, seed=0) for e in range(args.episodes)]
    n_tr = sum(r.n_transitions for r in recs)
    n_msgs = sum(3 * r.states.shape[0] + 1 + r.n_transitions for r in recs)

    from dlo_data.store.arrow_table import records_to_table
    from dlo_data.store.parquet_shard import write_parquet_shard
    from dlo_data.store.shard_sink import row_group_bounds

    def write_parquet(rs: list[EpisodeRecord], path: Path) -> None:
        write_parquet_shard(records_to_table(rs), path,
                            row_group_bounds([r.states.shape[0] for r in rs]), {})

    options: list[tuple[str, Callable[[list[EpisodeRecord], Path], Any], str]] = [
        ("parquet shard (anchor)", write_parquet, "parquet"),
        ("json (dlo-data, before)", write_json, "mcap"),
        ("foxglove-sdk", write_foxglove_sdk, "mcap"),
        ("mcap-protobuf-support", write_mcap_protobuf_support, "mcap"),
        ("dlo-data protobuf (numpy)", write_dlo_protobuf, "mcap"),
    ]
    options = [o for o in options if o[0].split(" ")[0] not in args.skip]
    cpu = {name: float("inf") for name, _, _ in options}
    sizes = {}
    for _ in range(args.repeats):  # interleaved: the CPUs are shared
        for name, fn, ext in options:
            path = args.out / f"{name.split(' ')[0]}.{ext}"
            path.unlink(missing_ok=True)
            c0 = time.process_time()
            fn(recs, path)
            cpu[name] = min(cpu[name], time.process_time() - c0)
            sizes[name] = path.stat().st_size
    for name, _, ext in options:
        if ext == "mcap":
            got = read_back(args.out / f"{name.split(' ')[0]}.{ext}")
            assert got == n_msgs, (name, got, n_msgs)
    anchor = "parquet shard (anchor)"
    print(f"\n{args.episodes} episodes, {n_tr:,} transitions, {n_msgs:,} MCAP messages; "
          f"best of {args.repeats}, CPU seconds (all threads)")
    print(f"{'writer':<28}{'CPU-s':>8}{'us/tr':>8}{'tr per CPU-s':>14}{'vs anchor':>11}"
          f"{'MB':>8}{'size vs Parquet':>17}")
    for name, _, _ in options:
        print(f"{name:<28}{cpu[name]:>8.3f}{cpu[name] / n_tr * 1e6:>8.1f}"
              f"{n_tr / cpu[name]:>14,.0f}{cpu[name] / cpu[anchor]:>10.2f}x"
              f"{sizes[name] / 1e6:>8.2f}{sizes[name] / sizes[anchor]:>16.2f}x")
    print("every MCAP file read back by mcap.reader (CRCs checked), protobuf decoded by "
          "mcap_protobuf from the file's schemas; same message count.")


if __name__ == "__main__":
    main()
