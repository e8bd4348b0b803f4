"""MCAP shards: the same episodes as the Parquet twin, for inspection in Foxglove.

Topics: `/rope/points` (foxglove.PointCloud of the 70 segments, float32 x/y/z, exact copy of the
state), `/rope/scene` (foxglove.SceneUpdate: the rope as a line strip, plus a grasp sphere and a
delta arrow per active hand), `/tf` (foxglove.FrameTransform world -> table, identity: the 3D
panel has its frame without setup), `/rope/state` and `/rope/action` (readable JSON).

One timeline for all shards: every episode owns its own time range on the log clock, so opening
several shards of a dataset in Foxglove lays them side by side instead of on top of each other.
Episode e starts at `episode_start_s(e)` = e x 3600 s unless the caller passes its own starts
(a release packs its episodes end to end, 1 s apart, in file order across all its shards);
within an episode the log time is the start plus the state's timestamp minus the episode's first
timestamp. Each message carries `episode_id` and `step`, `/rope/state` also the original
`timestamp`, and every shard holds a `dlo_data.timeline` metadata record (episode id -> start
and end, ns) with the rule; docs/interop.md has the details. Encoding: JSON (with the point
buffer in base64), the documented choice; its cost is measured in docs/interop.md.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from dlo_data.errors import DatasetCorruptError, DloDataError
from dlo_data.records import EpisodeRecord
from dlo_data.schema import HANDS
from dlo_data.store.mcap_schemas import TOPICS

_FLOAT32 = 7  # foxglove.NumericType.FLOAT32
_LINE_STRIP = 0  # foxglove.LineType.LINE_STRIP
# the viewer's (viewer.js) and the PNG/GIF views' hand colours, #1d4ed8 and #c026d3
_HAND_COLORS = {"left": {"r": 0x1D / 255, "g": 0x4E / 255, "b": 0xD8 / 255, "a": 1.0},
                "right": {"r": 0xC0 / 255, "g": 0x26 / 255, "b": 0xD3 / 255, "a": 1.0}}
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


def _point_cloud(points: np.ndarray, t_ns: int, episode_id: int, step: int) -> dict:
    return {
        "timestamp": _time(t_ns),
        "frame_id": FRAME,
        "pose": {"position": _ORIGIN, "orientation": _IDENTITY},
        "point_stride": 12,
        "fields": [{"name": n, "offset": 4 * i, "type": _FLOAT32} for i, n in enumerate("xyz")],
        "data": base64.b64encode(np.ascontiguousarray(points, dtype="<f4").tobytes()).decode(),
        "episode_id": episode_id, "step": step,
    }


def _frame_transform(t_ns: int) -> dict:
    return {"timestamp": _time(t_ns), "parent_frame_id": ROOT_FRAME, "child_frame_id": FRAME,
            "translation": _ORIGIN, "rotation": _IDENTITY}


def _entity(t_ns: int, name: str) -> dict:
    return {"timestamp": _time(t_ns), "frame_id": FRAME, "id": name,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
            "lines": [], "arrows": [], "spheres": []}


def _scene(points: np.ndarray, t_ns: int, action: dict | None, episode_id: int, step: int
           ) -> dict:
    """The rope as a line strip through the segment centres, and the grasp markers: a sphere on
    each grasped segment and an arrow along its commanded delta (none on the last state)."""
    rope = _entity(t_ns, "rope")
    rope["lines"].append({
        "type": _LINE_STRIP, "pose": {"position": _ORIGIN, "orientation": _IDENTITY},
        "thickness": 0.004, "scale_invariant": False,
        # for drawing, to 10 micrometres (the exact float32 state is in /rope/points)
        "points": [{"x": x, "y": y, "z": z}
                   for x, y, z in np.round(np.asarray(points, np.float64), 5).tolist()],
        "color": _ROPE_COLOR, "colors": [], "indices": [],
    })
    grasps = _entity(t_ns, "grasps")
    for hand in HANDS:
        a = (action or {}).get(hand)
        if not a or not a["active"]:
            continue
        p = [float(x) for x in points[a["index"]]]
        dx, dy = a["delta"]
        length = float(np.hypot(dx, dy))
        yaw = float(np.arctan2(dy, dx))
        position = {"x": p[0], "y": p[1], "z": p[2]}
        grasps["arrows"].append({
            "pose": {"position": position, "orientation": {
                "x": 0, "y": 0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}},
            "shaft_length": max(length * 0.7, 1e-4), "shaft_diameter": 0.003,
            "head_length": max(length * 0.3, 1e-4), "head_diameter": 0.008,
            "color": _HAND_COLORS[hand],
        })
        grasps["spheres"].append({
            "pose": {"position": position, "orientation": _IDENTITY},
            "size": {"x": 0.015, "y": 0.015, "z": 0.015}, "color": _HAND_COLORS[hand],
        })
    return {"deletions": [], "entities": [rope, grasps], "episode_id": episode_id, "step": step}


def _action_dict(rec: EpisodeRecord, t: int) -> dict:
    out: dict = {"episode_id": rec.episode_id, "step": t}
    for h, hand in enumerate(HANDS):
        out[hand] = {
            "active": bool(rec.active[t, h]),
            "index": int(rec.index[t, h]),
            "delta": [float(x) for x in rec.delta[t, h]],
        }
    return out


def write_mcap_shard(records: Sequence[EpisodeRecord], path: Path,
                     starts: Mapping[int, float] | None = None) -> None:
    """Write `records` to one MCAP file, each episode at its place on the shared timeline.

    `starts` (episode id -> seconds) overrides the default `episode_start_s` layout, e.g. with
    `packed_starts` over every episode of a release.
    """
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
        timeline: dict[str, list[int]] = {}
        for rec in records:
            e = rec.episode_id
            if starts is not None:
                log = _log_times(rec, float(starts[e]), None)
            else:
                log = _log_times(rec, episode_start_s(e), EPISODE_SLOT_S - EPISODE_GAP_S)
            timeline[str(e)] = [int(log[0]), int(log[-1])]
            ts = rec.timestamps_or_default()
            for t in range(rec.states.shape[0]):
                t_ns = int(log[t])
                action = _action_dict(rec, t) if t < rec.n_transitions else None
                msgs = {
                    "/rope/points": _point_cloud(rec.states[t], t_ns, e, t),
                    "/rope/scene": _scene(rec.states[t], t_ns, action, e, t),
                    "/rope/state": {
                        "episode_id": e, "step": t, "source": rec.source,
                        "rope_id": rec.rope_id, "recipe_id": rec.recipe_id,
                        "timestamp": float(ts[t]), "n_segments": int(rec.states.shape[1]),
                    },
                }
                if t == 0:
                    msgs["/tf"] = _frame_transform(t_ns)
                if action is not None:
                    msgs["/rope/action"] = action
                for topic, msg in msgs.items():
                    writer.add_message(
                        channel_id=channels[topic], log_time=t_ns, publish_time=t_ns,
                        data=json.dumps(msg, separators=(",", ":")).encode(), sequence=t,
                    )
        writer.add_metadata("dlo_data.timeline", {
            "rule": ("log time = episode start + (timestamp - first timestamp of the episode); "
                     "episodes: episode id -> [first, last] log time in ns"),
            "layout": "default: episode_id x 3600 s" if starts is None else "packed",
            "episodes": json.dumps(timeline, separators=(",", ":")),
        })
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
