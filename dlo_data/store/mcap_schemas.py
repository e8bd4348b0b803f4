"""JSON Schemas of the MCAP topics of a JSON twin (`write_mcap_shard(encoding="json")`, and every
file from before issue 34); the foxglove.* names make Foxglove draw them natively. The default
protobuf twin uses the schemas of `store/proto_schemas.py`."""

from __future__ import annotations

from typing import Any

_VEC3 = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_QUAT = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("r", "g", "b", "a")},
}

POINT_CLOUD: dict[str, Any] = {
    "title": "foxglove.PointCloud",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": _POSE,
        "point_stride": {"type": "integer"},
        "fields": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "name": {"type": "string"},
                    "offset": {"type": "integer"},
                    "type": {"type": "integer"},
                },
            },
        },
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}

SCENE_UPDATE: dict[str, Any] = {
    "title": "foxglove.SceneUpdate",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "lines": {"type": "array", "items": {"type": "object"}},
                    "arrows": {"type": "array", "items": {"type": "object"}},
                    "spheres": {"type": "array", "items": {"type": "object"}},
                },
            },
        },
    },
}

FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
}

# Every rope message names its episode and step (extra properties Foxglove ignores in drawing
# and shows in the raw message view): the shared timeline stays readable without a lookup.
_WHERE = {"episode_id": {"type": "integer"}, "step": {"type": "integer"}}
POINT_CLOUD["properties"].update(_WHERE)
SCENE_UPDATE["properties"].update(_WHERE)

ROPE_STATE = {
    "title": "dlo_data.RopeState",
    "type": "object",
    "properties": {
        "episode_id": {"type": "integer"},
        "step": {"type": "integer"},
        "source": {"type": "string"},
        "rope_id": {"type": "string"},
        "recipe_id": {"type": "string"},
        "timestamp": {"type": "number", "description": "seconds"},
        "n_segments": {"type": "integer"},
    },
}

_HAND = {
    "type": "object",
    "properties": {
        "active": {"type": "boolean"},
        "index": {"type": "integer"},
        "delta": {"type": "array", "items": {"type": "number"}, "description": "metres"},
    },
}

BIMANUAL_ACTION = {
    "title": "dlo_data.BimanualAction",
    "type": "object",
    "properties": {
        "episode_id": {"type": "integer"},
        "step": {"type": "integer"},
        "left": _HAND,
        "right": _HAND,
    },
}

TOPICS = {
    "/rope/points": ("foxglove.PointCloud", POINT_CLOUD),
    "/rope/scene": ("foxglove.SceneUpdate", SCENE_UPDATE),
    "/tf": ("foxglove.FrameTransform", FRAME_TRANSFORM),
    "/rope/state": ("dlo_data.RopeState", ROPE_STATE),
    "/rope/action": ("dlo_data.BimanualAction", BIMANUAL_ACTION),
}
