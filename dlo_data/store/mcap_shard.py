"""MCAP shards: the same episodes as the Parquet twin, for inspection in Foxglove.

Topics: `/rope/points` (foxglove.PointCloud of the 70 segments, float32 x/y/z, exact copy of the
state), `/rope/scene` (foxglove.SceneUpdate: grasp sphere and delta arrow per active hand),
`/rope/state` and `/rope/action` (readable JSON). Episodes are laid end to end on the log clock
with a one-second gap so Foxglove's timeline plays them in order.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from dlo_data.errors import DatasetCorruptError
from dlo_data.records import EpisodeRecord
from dlo_data.store.mcap_schemas import TOPICS

_FLOAT32 = 7  # foxglove.NumericType.FLOAT32
# the viewer's (viewer.js) and the PNG/GIF views' hand colours, #1d4ed8 and #c026d3
_HAND_COLORS = {"left": {"r": 0x1D / 255, "g": 0x4E / 255, "b": 0xD8 / 255, "a": 1.0},
                "right": {"r": 0xC0 / 255, "g": 0x26 / 255, "b": 0xD3 / 255, "a": 1.0}}
_EPISODE_GAP_S = 1.0


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def _point_cloud(points: np.ndarray, t_ns: int) -> dict:
    return {
        "timestamp": _time(t_ns),
        "frame_id": "table",
        "pose": {"position": {"x": 0, "y": 0, "z": 0},
                 "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
        "point_stride": 12,
        "fields": [{"name": n, "offset": 4 * i, "type": _FLOAT32} for i, n in enumerate("xyz")],
        "data": base64.b64encode(np.ascontiguousarray(points, dtype="<f4").tobytes()).decode(),
    }


def _scene(points: np.ndarray, t_ns: int, action: dict) -> dict:
    """Grasp markers: a sphere on each grasped segment and an arrow along its commanded delta.

    The rope itself is drawn from `/rope/points`; repeating its 70 points here as JSON would
    triple the shard size and the write time.
    """
    entity: dict = {
        "timestamp": _time(t_ns), "frame_id": "table", "id": "grasps",
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
        "lines": [], "arrows": [], "spheres": [],
    }
    for hand in ("left", "right"):
        a = action[hand]
        if not a["active"]:
            continue
        p = [float(x) for x in points[a["index"]]]
        dx, dy = a["delta"]
        length = float(np.hypot(dx, dy))
        yaw = float(np.arctan2(dy, dx))
        position = {"x": p[0], "y": p[1], "z": p[2]}
        entity["arrows"].append({
            "pose": {"position": position, "orientation": {
                "x": 0, "y": 0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}},
            "shaft_length": max(length * 0.7, 1e-4), "shaft_diameter": 0.003,
            "head_length": max(length * 0.3, 1e-4), "head_diameter": 0.008,
            "color": _HAND_COLORS[hand],
        })
        entity["spheres"].append({
            "pose": {"position": position, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
            "size": {"x": 0.015, "y": 0.015, "z": 0.015}, "color": _HAND_COLORS[hand],
        })
    return {"deletions": [], "entities": [entity]}


def _action_dict(rec: EpisodeRecord, t: int) -> dict:
    out: dict = {"episode_id": rec.episode_id, "step": t}
    for h, hand in enumerate(("left", "right")):
        out[hand] = {
            "active": bool(rec.active[t, h]),
            "index": int(rec.index[t, h]),
            "delta": [float(x) for x in rec.delta[t, h]],
        }
    return out


def write_mcap_shard(records: Sequence[EpisodeRecord], path: Path) -> None:
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="", library="dlo-data")
        channels = {}
        for topic, (name, schema) in TOPICS.items():
            sid = writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode()
            )
            channels[topic] = writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
        clock = 0.0
        for rec in records:
            ts = rec.timestamps_or_default()
            base = clock - float(ts[0])
            for t in range(rec.states.shape[0]):
                t_ns = int(round((base + float(ts[t])) * 1e9))
                action = _action_dict(rec, t) if t < rec.n_transitions else None
                msgs = {
                    "/rope/points": _point_cloud(rec.states[t], t_ns),
                    "/rope/state": {
                        "episode_id": rec.episode_id, "step": t, "source": rec.source,
                        "rope_id": rec.rope_id, "recipe_id": rec.recipe_id,
                        "timestamp": float(ts[t]), "n_segments": int(rec.states.shape[1]),
                    },
                }
                if action is not None:
                    msgs["/rope/action"] = action
                    msgs["/rope/scene"] = _scene(rec.states[t], t_ns, action)
                for topic, msg in msgs.items():
                    writer.add_message(
                        channel_id=channels[topic], log_time=t_ns, publish_time=t_ns,
                        data=json.dumps(msg, separators=(",", ":")).encode(), sequence=t,
                    )
            clock = base + float(ts[-1]) + _EPISODE_GAP_S
        writer.finish()


def iter_mcap_states(path: Path) -> Iterator[tuple[int, int, np.ndarray]]:
    """(episode_id, step, points (N, 3) float32) for every state, CRCs checked."""
    from mcap.reader import make_reader

    episode_by_time: dict[int, tuple[int, int]] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            pending: dict[int, np.ndarray] = {}
            for _schema, channel, message in reader.iter_messages(
                topics=["/rope/state", "/rope/points"]
            ):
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
    except Exception as exc:  # any decode failure deep in mcap/zstd means a corrupt file
        raise DatasetCorruptError(f"unreadable MCAP file ({exc!r})", file=str(path)) from exc
