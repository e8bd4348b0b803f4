"""Reader for ROS 2 bags (MCAP or SQLite storage) of a RealSense camera, without ROS.

Uses `rosbags` (pure Python). Topics, matched by suffix so any camera namespace works:
```
.../color/image_raw                     sensor_msgs/Image rgb8/bgr8 (or .../compressed JPEG/PNG)
.../aligned_depth_to_color/image_raw    sensor_msgs/Image 16UC1 (mm, ROS convention) or 32FC1 (m)
.../color/camera_info                   sensor_msgs/CameraInfo: intrinsics and distortion
/rope/action                            std_msgs/String: one JSON action per transition, in the
                                        schema's form (left_active, left_index, left_delta, ...)
camera.json beside or inside the bag    T_table_from_camera (and optionally depth_scale)
```
Rest frames: the state before action k is the last colour frame stamped at or before the
action message; the final state is the last colour frame of the bag. Depth is paired to colour by
header stamp. Pass 1 reads only stamps (from the raw CDR header) and the small topics; pass 2
decodes just the chosen frames, so memory stays bounded however long the bag is.
"""

from __future__ import annotations

import bisect
import json
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.errors import MissingDependencyError
from dlo_data.ingest import perceive_frames as pf
from dlo_data.ingest.base import IngestContext, Recording
from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.frames import Frame, check_counts, episodes_from_frames
from dlo_data.ingest.images import decode_color, decode_depth
from dlo_data.ingest.limits import check_regular, read_text
from dlo_data.ingest.rgbd import parse_schema_rows
from dlo_data.records import EpisodeRecord

FORMAT = "rosbag"
DESCRIPTION = "ROS 2 bag folders (metadata.yaml + .mcap/.db3) with colour, depth, camera_info"
COLOR_SUFFIXES = ("/color/image_raw", "/color/image_raw/compressed", "/color/image_rect_raw")
DEPTH_SUFFIXES = ("/aligned_depth_to_color/image_raw",)
INFO_SUFFIX = "/color/camera_info"
ACTION_TOPIC = "/rope/action"
ROS_DEPTH_SCALE = 0.001  # 16UC1 depth is millimetres in ROS (REP 118); realsense-ros forces it
FLOAT_DEPTH_SCALE = 0.0001  # 32FC1 metres are stored as counts of 0.1 mm
PAIR_TOLERANCE_NS = 20_000_000  # colour and depth stamps further apart than this are not a pair


def _rosbags() -> Any:
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise MissingDependencyError(
            "reading ROS 2 bags needs rosbags: pip install 'dlo-data[ingest]' (or rosbags)"
        ) from None
    return AnyReader, get_typestore(Stores.ROS2_HUMBLE)


def _is_bag(d: Path) -> bool:
    return d.is_dir() and (d / "metadata.yaml").is_file()


def detect(src: Path) -> bool:
    return _is_bag(src) or (src.is_dir() and any(
        _is_bag(p.parent) for p in src.rglob("metadata.yaml")))


def discover(src: Path) -> list[Recording]:
    if _is_bag(src):
        return [Recording(src, FORMAT, src.name)]
    bags = sorted(p.parent for p in src.rglob("metadata.yaml") if _is_bag(p.parent))
    return [Recording(b, FORMAT, str(b.relative_to(src))) for b in bags]


def _stamp_ns(raw: bytes | memoryview) -> int:
    """Header stamp of a CDR-serialised stamped message, without deserialising the image."""
    little = raw[1] == 1
    sec, nsec = struct.unpack("<iI" if little else ">iI", bytes(raw[4:12]))
    return sec * 1_000_000_000 + nsec


def _topic(connections: list[Any], suffixes: tuple[str, ...], what: str, bag: Path) -> Any:
    hits = [c for c in connections if c.topic.endswith(suffixes)]
    if not hits:
        names = sorted({c.topic for c in connections})
        raise IngestError(f"no {what} topic (*{suffixes[0]}) among {names}", file=str(bag),
                          reason="missing_depth" if what == "depth" else "missing_topic")
    return hits[0]


def _camera(bag: Path, info: Any, depth_encoding: str) -> Any:
    extr: dict[str, Any] = {}
    for p in (bag / "camera.json", bag.parent / f"{bag.name}.camera.json"):
        if p.is_file():
            extr = json.loads(read_text(p))
            break
    if "T_table_from_camera" not in extr:
        raise IngestError(
            "no camera-to-table transform: put camera.json with T_table_from_camera (4x4) in "
            "the bag folder", file=str(bag), reason="no_camera")
    scale = FLOAT_DEPTH_SCALE if depth_encoding == "32FC1" else ROS_DEPTH_SCALE
    d = {"K": list(info.k), "width": int(info.width), "height": int(info.height),
         "distortion": [float(x) for x in info.d] if any(info.d) else [],
         "depth_scale": extr.get("depth_scale", scale),
         "T_table_from_camera": extr["T_table_from_camera"]}
    return pf.camera_from_dict(d, file=f"{bag}: {INFO_SUFFIX} + camera.json")


def _color(msg: Any, name: str, k: int) -> np.ndarray:
    if hasattr(msg, "format"):  # CompressedImage
        return decode_color(bytes(msg.data), file=name, frame=k)
    enc = msg.encoding.lower()
    if enc not in ("rgb8", "bgr8", "rgba8", "bgra8"):
        raise IngestError(f"colour encoding {msg.encoding!r} is not rgb8/bgr8", file=name,
                          frame=k, reason="bad_image")
    ch = 4 if enc.endswith("a8") else 3
    img = np.frombuffer(bytes(msg.data), np.uint8)
    if img.size != msg.step * msg.height:
        raise IngestError(f"image data has {img.size} bytes, expected step x height = "
                          f"{msg.step * msg.height}", file=name, frame=k, reason="corrupt_image")
    img = img.reshape(msg.height, msg.step)[:, : msg.width * ch].reshape(msg.height, msg.width,
                                                                        ch)[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1] if enc.startswith("bgr") else img)


def _depth(msg: Any, name: str, k: int) -> np.ndarray:
    if hasattr(msg, "format"):
        return decode_depth(bytes(msg.data), file=name, frame=k)
    enc = msg.encoding.upper()
    dtype = {"16UC1": np.uint16, "MONO16": np.uint16, "32FC1": np.float32}.get(enc)
    if dtype is None:
        raise IngestError(f"depth encoding {msg.encoding!r} is not 16UC1 or 32FC1", file=name,
                          frame=k, reason="bad_depth")
    raw = np.frombuffer(bytes(msg.data), np.dtype(dtype).newbyteorder(
        ">" if msg.is_bigendian else "<"))
    itemsize = np.dtype(dtype).itemsize
    if raw.size * itemsize != msg.step * msg.height:
        raise IngestError("depth data size does not match step x height", file=name, frame=k,
                          reason="corrupt_image")
    arr = raw.reshape(msg.height, msg.step // itemsize)[:, : msg.width]
    if dtype is np.float32:
        m = np.nan_to_num(arr.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        return np.clip(np.round(m / FLOAT_DEPTH_SCALE), 0, 65535).astype(np.uint16)
    return arr.astype(np.uint16)


def read(recording: Recording, ctx: IngestContext) -> Iterator[EpisodeRecord]:
    AnyReader, typestore = _rosbags()
    bag = recording.path
    for p in sorted(bag.iterdir()):  # the bag's own files: a FIFO or device is refused
        if p.suffix in (".mcap", ".db3", ".yaml"):
            check_regular(p)
    try:
        reader = AnyReader([bag], default_typestore=typestore)
        reader.open()
    except Exception as e:  # rosbags raises its own error types for every kind of bad bag
        raise IngestError(f"cannot open ROS 2 bag: {e}", file=str(bag),
                          reason="unreadable") from None
    try:
        yield from _read_open(reader, bag, recording, ctx)
    finally:
        reader.close()


def _read_open(reader: Any, bag: Path, recording: Recording, ctx: IngestContext
               ) -> Iterator[EpisodeRecord]:
    conns = list(reader.connections)
    color_c = _topic(conns, COLOR_SUFFIXES, "colour", bag)
    depth_c = _topic(conns, DEPTH_SUFFIXES, "depth", bag)
    info_c = _topic(conns, (INFO_SUFFIX,), "camera_info", bag)
    action_c = [c for c in conns if c.topic == ACTION_TOPIC]
    if not action_c:
        raise IngestError(f"no {ACTION_TOPIC} topic (std_msgs/String, one JSON rope action per "
                          "transition): joint states are not the rope action", file=str(bag),
                          reason="no_rope_action")
    # pass 1: stamps of every image, the camera info and the actions
    color_ns: list[int] = []
    depth_ns: list[int] = []
    info = None
    action_rows: list[dict[str, Any]] = []
    action_ns: list[int] = []
    depth_encoding = "16UC1"
    for con, t, raw in reader.messages(connections=[color_c, depth_c, info_c, *action_c]):
        if con.id == color_c.id:
            color_ns.append(_stamp_ns(raw))
        elif con.id == depth_c.id:
            if not depth_ns and depth_c.msgtype.endswith("/Image"):
                depth_encoding = reader.deserialize(raw, con.msgtype).encoding.upper()
            depth_ns.append(_stamp_ns(raw))
        elif con.id == info_c.id:
            info = info or reader.deserialize(raw, con.msgtype)
        else:
            msg = reader.deserialize(raw, con.msgtype)
            try:
                row = json.loads(msg.data)
            except json.JSONDecodeError as e:
                raise IngestError(f"{ACTION_TOPIC} message {len(action_rows)} is not JSON: {e}",
                                  file=str(bag), frame=len(action_rows),
                                  reason="bad_actions") from None
            action_rows.append(row)
            action_ns.append(t)
    if info is None:
        raise IngestError(f"{info_c.topic} has no messages", file=str(bag), reason="no_camera")
    if not depth_ns:
        raise IngestError(f"{depth_c.topic} has no messages: perception needs aligned depth",
                          file=str(bag), frame=0, reason="missing_depth")
    camera = _camera(bag, info, depth_encoding)
    actions = parse_schema_rows(action_rows, f"{bag}:{ACTION_TOPIC}")
    order = sorted(range(len(color_ns)), key=lambda i: color_ns[i])
    stamps = [color_ns[i] for i in order]
    chosen: list[int] = []  # colour stamps of the rest frames
    for k, t in enumerate(action_ns):
        j = bisect.bisect_right(stamps, t) - 1
        if j < 0:
            raise IngestError(f"action {k} comes before the first colour frame", file=str(bag),
                              frame=k, reason="count_mismatch")
        if chosen and stamps[j] == chosen[-1]:
            raise IngestError(f"actions {k - 1} and {k} have no colour frame between them",
                              file=f"{bag}:{ACTION_TOPIC}", frame=k, reason="count_mismatch")
        chosen.append(stamps[j])
    if stamps and (not chosen or stamps[-1] > chosen[-1]):
        chosen.append(stamps[-1])
    check_counts(len(chosen), len(actions), file=str(bag), actions_file=f"{bag}:{ACTION_TOPIC}")
    depth_sorted = sorted(depth_ns)
    pair: dict[int, int] = {}
    for k, t in enumerate(chosen):
        j = bisect.bisect_left(depth_sorted, t)
        near = [d for d in depth_sorted[max(j - 1, 0): j + 1] if abs(d - t) <= PAIR_TOLERANCE_NS]
        if near:
            pair[k] = min(near, key=lambda d: abs(d - t))
    want_color = {t: k for k, t in enumerate(chosen)}
    want_depth = {d: k for k, d in pair.items()}

    def frames() -> Iterator[Frame]:
        pending: dict[int, Frame] = {}
        nxt = 0

        def ready(k: int) -> bool:
            fr = pending.get(k)
            return fr is not None and fr.color is not None and (
                fr.depth is not None or k not in pair or fr.problem is not None)

        for con, _t, raw in reader.messages(connections=[color_c, depth_c]):
            s = _stamp_ns(raw)
            is_color = con.id == color_c.id
            k = (want_color if is_color else want_depth).get(s)
            if k is None or k < nxt:
                continue
            name = f"{bag}:{con.topic}@{s / 1e9:.6f}"
            fr = pending.setdefault(k, Frame(index=k, file=f"{bag}:{color_c.topic}@"
                                             f"{chosen[k] / 1e9:.6f}", timestamp=chosen[k] / 1e9))
            try:
                msg = reader.deserialize(raw, con.msgtype)
                if is_color:
                    fr.color = _color(msg, name, k)
                    if k not in pair:
                        fr.problem = ("missing_depth", "no depth frame within "
                                      f"{PAIR_TOLERANCE_NS / 1e6:g} ms of this colour frame")
                else:
                    fr.depth = _depth(msg, name, k)
            except IngestError as e:
                if e.kind != "corrupt_image":
                    raise
                fr.problem = (e.kind, e.reason)
                fr.color = fr.color if fr.color is not None else np.zeros((1, 1, 3), np.uint8)
            while ready(nxt):
                yield pending.pop(nxt)
                nxt += 1
        while nxt < len(chosen):  # whatever never completed
            fr = pending.pop(nxt, None) or Frame(index=nxt, file=str(bag))
            if fr.problem is None:
                fr.problem = ("missing_image", "colour or depth message missing")
            yield fr
            nxt += 1

    yield from episodes_from_frames(
        frames(), actions, camera=camera, recording=recording, ctx=ctx,
        actions_file=f"{bag}:{ACTION_TOPIC}",
        meta={"color_topic": color_c.topic, "depth_topic": depth_c.topic,
              "camera": pf.camera_to_dict(camera)},
    )
