"""MCAP shards on one timeline, read with the independent `mcap` reader (not our own helper):
every episode its own time range across shards, the episode id in each message, the rope as a
line strip and a world -> table FrameTransform."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _mcap_helpers import messages

from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.store.manifest import load_manifest
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode

mcap_reader = pytest.importorskip("mcap.reader")


def _ranges(paths: list[Path]) -> tuple[dict[int, tuple[int, int]], dict[str, int], list]:
    """Per episode (first, last) log time over all files, message counts per topic, lines."""
    ranges: dict[int, list[int]] = {}
    topics: dict[str, int] = {}
    lines = []
    for p in paths:
        state_times, point_times = set(), set()
        for schema, topic, msg, doc in messages(p):
            topics[topic] = topics.get(topic, 0) + 1
            if topic == "/tf":
                assert schema == "foxglove.FrameTransform"
                assert (doc["parent_frame_id"], doc["child_frame_id"]) == ("world", "table")
                continue
            if topic == "/rope/points" and "episode_id" not in doc:  # protobuf: no ids,
                point_times.add(msg.log_time)  # its /rope/state (same log time) has them
                continue
            if topic == "/rope/state":
                state_times.add(msg.log_time)
            e = doc["episode_id"]
            r = ranges.setdefault(e, [msg.log_time, msg.log_time])
            r[0], r[1] = min(r[0], msg.log_time), max(r[1], msg.log_time)
            if topic == "/rope/scene":
                assert schema == "foxglove.SceneUpdate"
                rope = doc["entities"][0]
                assert rope["id"] == "rope" and rope["frame_id"] == "table"
                lines.append((e, doc["step"], rope["lines"][0]))
        assert point_times <= state_times
    return {e: (a, b) for e, (a, b) in ranges.items()}, topics, lines


def _no_overlap(ranges: dict[int, tuple[int, int]]) -> None:
    spans = sorted(ranges.values())
    for (_a0, a1), (b0, _b1) in zip(spans, spans[1:]):
        assert a1 < b0, "two episodes share time on the timeline"


def test_release_shards_share_one_timeline(tmp_path: Path) -> None:
    src = tmp_path / "sim"
    with DatasetWriter(src, source={"kind": "sim"}, write_mcap=False) as w:
        for e in range(30):
            w.add(random_episode(e, 3, seed=4, rope_id="sim"))
    rel = tmp_path / "REL"
    m = build_release([src], rel, ReleaseOptions(figures=False, target_shard_bytes=6 * 900))
    paths = [rel / s.mcap.path for s in m.shards]
    assert len(paths) > 4
    ranges, topics, lines = _ranges(paths)
    assert set(ranges) == set(m.episodes.id)
    _no_overlap(ranges)
    # the timeline is compact: episodes 1 s apart, each as long as its timestamps say
    total = max(b for _, b in ranges.values()) - min(a for a, _ in ranges.values())
    assert total == pytest.approx((30 * 6.0 + 29 * 1.0) * 1e9)  # 3 steps x 2 s, 1 s gaps
    rows = sum(s.rows for s in m.shards)
    assert topics["/rope/points"] == topics["/rope/scene"] == topics["/rope/state"] == rows
    assert topics["/tf"] == m.n_episodes and topics["/rope/action"] == m.n_transitions
    # the line strip is the rope state
    from dlo_data.store.reader import open_dataset

    ds = open_dataset(rel)
    e, step, line = lines[5]
    assert line["type"] == 0 and len(line["points"]) == 70
    pts = np.array([[p["x"], p["y"], p["z"]] for p in line["points"]])
    np.testing.assert_allclose(pts, ds.episode(e).states[step], atol=6e-6)
    # every shard says how its clock maps
    with open(paths[0], "rb") as f:
        meta = {r.name: r.metadata for r in mcap_reader.make_reader(f).iter_metadata()}
    timeline = json.loads(meta["dlo_data.timeline"]["episodes"])
    assert {int(k): tuple(v) for k, v in timeline.items()} == {
        int(k): ranges[int(k)] for k in timeline}


def test_plain_dataset_shards_place_episodes_by_id(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "sim"}, target_shard_bytes=5 * 900) as w:
        for e in range(12):
            w.add(random_episode(e, 3, seed=3, rope_id="sim"))
    m = load_manifest(root)
    paths = [root / s.mcap.path for s in m.shards]
    assert len(paths) > 2
    ranges, _, _ = _ranges(paths)
    _no_overlap(ranges)
    for e, (a, _b) in ranges.items():
        assert a == e * 3600 * 10**9  # episode e starts at e hours
