"""Protobuf schemas of the MCAP twin: Foxglove's own (from `foxglove-schemas-protobuf`) and ours.

`/rope/points`, `/rope/scene` and `/tf` use the official `foxglove.PointCloud`,
`foxglove.SceneUpdate` and `foxglove.FrameTransform`, whose file descriptors come straight from
the `foxglove_schemas_protobuf` package; `/rope/state` and `/rope/action` use
`dlo_data.RopeState` and `dlo_data.BimanualAction`, defined here as a proto3 file
(`dlo_data/rope.proto`, text in `ROPE_PROTO`). Each MCAP schema record holds a serialized
`google.protobuf.FileDescriptorSet` with the message's file and every file it imports (the MCAP
protobuf profile), so any reader decodes the messages from the file alone.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

# proto3, as registered in every file (the descriptor below is built from the same fields)
ROPE_PROTO = """\
syntax = "proto3";
package dlo_data;

// One stored state (the Parquet row of the same episode and step).
message RopeState {
  int64 episode_id = 1;
  int64 step = 2;
  string source = 3;     // "sim" or "real"
  string rope_id = 4;
  string recipe_id = 5;
  double timestamp = 6;  // seconds, the episode's own clock
  uint32 n_segments = 7;
}

message HandAction {
  bool active = 1;
  int64 index = 2;             // grasped segment
  repeated double delta = 3;   // (dx, dy) in metres, packed
}

// The action taken from state `step` (none on an episode's last state).
message BimanualAction {
  int64 episode_id = 1;
  int64 step = 2;
  HandAction left = 3;
  HandAction right = 4;
}
"""

_ROPE_FILE = "dlo_data/rope.proto"
_T = {"int64": 3, "uint32": 13, "string": 9, "double": 1, "bool": 8, "message": 11}
_ROPE_MESSAGES: dict[str, list[tuple[str, int, str, bool]]] = {  # name, number, type, repeated
    "RopeState": [("episode_id", 1, "int64", False), ("step", 2, "int64", False),
                  ("source", 3, "string", False), ("rope_id", 4, "string", False),
                  ("recipe_id", 5, "string", False), ("timestamp", 6, "double", False),
                  ("n_segments", 7, "uint32", False)],
    "HandAction": [("active", 1, "bool", False), ("index", 2, "int64", False),
                   ("delta", 3, "double", True)],
    "BimanualAction": [("episode_id", 1, "int64", False), ("step", 2, "int64", False),
                       ("left", 3, ".dlo_data.HandAction", False),
                       ("right", 4, ".dlo_data.HandAction", False)],
}


def _rope_file() -> Any:
    from google.protobuf import descriptor_pb2

    fdp = descriptor_pb2.FileDescriptorProto(name=_ROPE_FILE, package="dlo_data",
                                             syntax="proto3")
    for name, fields in _ROPE_MESSAGES.items():
        msg = fdp.message_type.add(name=name)
        for fname, number, ftype, repeated in fields:
            # no json_name: protobufjs (Foxglove) would show it instead of the field's name
            f = msg.field.add(name=fname, number=number)
            f.label = f.LABEL_REPEATED if repeated else f.LABEL_OPTIONAL
            if ftype.startswith("."):
                f.type, f.type_name = f.TYPE_MESSAGE, ftype
            else:
                f.type = _T[ftype]
    return fdp


def _descriptor_set(file_descriptor: Any) -> bytes:
    """A FileDescriptorSet of `file_descriptor` and its imports, dependencies first."""
    from google.protobuf import descriptor_pb2

    out = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(out.file.add())

    add(file_descriptor)
    return out.SerializeToString()


@lru_cache(maxsize=1)
def rope_pool() -> Any:
    """A descriptor pool holding `dlo_data/rope.proto`."""
    from google.protobuf import descriptor_pool

    pool = descriptor_pool.DescriptorPool()
    pool.Add(_rope_file())
    return pool


def rope_class(name: str) -> Any:
    """The message class of `dlo_data.<name>` (RopeState, HandAction, BimanualAction)."""
    from google.protobuf import message_factory

    return message_factory.GetMessageClass(rope_pool().FindMessageTypeByName(f"dlo_data.{name}"))


@lru_cache(maxsize=1)
def topics() -> dict[str, tuple[str, bytes]]:
    """topic -> (schema name, FileDescriptorSet bytes), as registered in every file."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    rope = rope_pool().FindFileByName(_ROPE_FILE)
    return {
        "/rope/points": ("foxglove.PointCloud", _descriptor_set(PointCloud.DESCRIPTOR.file)),
        "/rope/scene": ("foxglove.SceneUpdate", _descriptor_set(SceneUpdate.DESCRIPTOR.file)),
        "/tf": ("foxglove.FrameTransform", _descriptor_set(FrameTransform.DESCRIPTOR.file)),
        "/rope/state": ("dlo_data.RopeState", _descriptor_set(rope)),
        "/rope/action": ("dlo_data.BimanualAction", _descriptor_set(rope)),
    }


def message_class(schema_name: str, descriptor_set: bytes) -> Any:
    """The message class of `schema_name` built from a file's own FileDescriptorSet (how a
    reader that knows nothing of our code decodes the messages)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
