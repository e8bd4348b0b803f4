"""MCAP messages as plain dicts through the official readers, whatever the file's encoding.

JSON messages are `json.loads`; protobuf ones are decoded by `mcap_protobuf`'s decoder (classes
built from the file's own schemas) and turned into the same shape: field names as in the
schema, bytes as bytes, a point cloud's `data` as bytes either way (JSON's base64 decoded), and
the episode and step of a scene from its rope entity's metadata.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def to_dict(msg: Any) -> dict:
    out: dict = {}
    for f in msg.DESCRIPTOR.fields:
        v = getattr(msg, f.name)
        if f.message_type is not None:
            out[f.name] = [to_dict(x) for x in v] if f.is_repeated else to_dict(v)
        else:
            out[f.name] = list(v) if f.is_repeated else v
    return out


def messages(path: Path) -> Iterator[tuple[str, str, Any, dict]]:
    """(schema name, topic, mcap message, document) of every message, CRCs checked."""
    import pytest
    from mcap.reader import make_reader

    # the official protobuf decoder is a dev/all extra: a core-only install (the 3.10 check)
    # skips the tests that read messages through it
    DecoderFactory = pytest.importorskip("mcap_protobuf.decoder").DecoderFactory  # noqa: N806

    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for schema, ch, msg in reader.iter_messages():
            if ch.message_encoding == "json":
                doc = json.loads(msg.data)
                if ch.topic == "/rope/points":
                    doc["data"] = base64.b64decode(doc["data"])
            else:
                if schema.id not in decoders:
                    decoders[schema.id] = factory.decoder_for(ch.message_encoding, schema)
                doc = to_dict(decoders[schema.id](msg.data))
                if ch.topic == "/rope/scene":
                    meta = {kv["key"]: kv["value"] for kv in doc["entities"][0]["metadata"]}
                    doc["episode_id"], doc["step"] = int(meta["episode_id"]), int(meta["step"])
            yield schema.name, ch.topic, msg, doc


def cloud_xyz(doc: dict) -> Any:
    """(N, 3) float32 of a point cloud document, read by its own `fields` and `point_stride`
    (FLOAT32 = 7, FLOAT64 = 8 at any offsets: the JSON twin's 12-byte points and the protobuf
    twin's 29-byte ones), FLOAT64 values required to be float32 values exactly."""
    import numpy as np

    stride = int(doc["point_stride"])
    rows = np.frombuffer(doc["data"], np.uint8).reshape(-1, stride)
    by_name = {f["name"]: (int(f["offset"]), int(f["type"])) for f in doc["fields"]}
    cols = []
    for c in "xyz":
        offset, kind = by_name[c]
        width, dt = {7: (4, "<f4"), 8: (8, "<f8")}[kind]
        v = rows[:, offset:offset + width].copy().view(dt)[:, 0]
        assert np.array_equal(v.astype(np.float32).astype(v.dtype), v, equal_nan=True)
        cols.append(v.astype(np.float32))
    return np.stack(cols, axis=1)
