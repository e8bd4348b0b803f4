"""The protobuf MCAP twin read by the official TypeScript reader (`@mcap/core`, CRCs validated)
and decoded by protobufjs from the file's own schemas, as Foxglove does (tests/node/).

Needs node and the three packages of tests/node/package.json (`npm install --prefix tests/node`,
or NODE_PATH to a node_modules holding them); skipped otherwise.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dlo_data.store import mcap_proto as MP
from dlo_data.store import mcap_shard as M
from dlo_data.synthetic import random_episode

NODE_DIR = Path(__file__).parent / "node"


def _node_env() -> dict[str, str]:
    paths = [p for p in (os.environ.get("NODE_PATH", ""), str(NODE_DIR / "node_modules")) if p]
    return dict(os.environ, NODE_PATH=os.pathsep.join(paths))


def _node_ready() -> str:
    if shutil.which("node") is None:
        return "no node"
    probe = subprocess.run(["node", "-e", "require('@mcap/core'); require('fzstd'); "
                            "require('protobufjs/ext/descriptor')"],
                           env=_node_env(), capture_output=True, text=True)
    return "" if probe.returncode == 0 else "npm install --prefix tests/node (not installed)"


def test_mcap_core_and_protobufjs_decode_the_twin(tmp_path: Path) -> None:
    why = _node_ready()
    if why:
        pytest.skip(why)
    recs = [random_episode(e, 5, seed=1) for e in range(3)]
    recs[0].active[1] = [True, True]
    path = tmp_path / "a.mcap"
    M.write_mcap_shard(recs, path)
    out = subprocess.run(["node", str(NODE_DIR / "read_mcap.cjs"), str(path), "2"],
                         env=_node_env(), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["counts"] == {"/rope/points": 18, "/rope/scene": 18, "/rope/state": 18,
                             "/tf": 3, "/rope/action": 15, "/rope/columns": 18}
    first = got["first"]
    assert [m["topic"] for m in first[:5]] == list(MP.ORDER)
    rec = recs[0]
    for m in first:
        msg, t = m["message"], None
        if m["topic"] == "/rope/state":
            assert (msg["episode_id"], msg["source"], msg["n_segments"]) == (0, "sim", 70)
        if m["topic"] == "/rope/points":
            assert m["schema"] == ".foxglove.PointCloud"
            # the fields as protobufjs decoded them: FLOAT64 (8) x, y, z in each point
            fields = {f["name"]: (f["offset"], f["type"]) for f in msg["fields"]}
            assert fields == {"x": (3, 8), "y": (12, 8), "z": (21, 8)}
            raw = np.frombuffer(base64.b64decode(msg["data"]), np.uint8)
            rows = raw.reshape(-1, msg["point_stride"])
            pts = np.stack([rows[:, o:o + 8].copy().view("<f8")[:, 0]
                            for o, _ in fields.values()], axis=1).astype(np.float32)
            t = [i for i in range(rec.states.shape[0])
                 if np.array_equal(rec.states[i], pts)]
            assert t, "point cloud is no state of the episode"
        if m["topic"] == "/rope/scene":
            rope, grasps = msg["entities"]
            meta = {kv["key"]: kv["value"] for kv in rope["metadata"]}
            step = int(meta["step"])
            line = np.array([[p["x"], p["y"], p["z"]] for p in rope["lines"][0]["points"]])
            np.testing.assert_array_equal(line, MP.strip_points(rec.states[step]))
            if step == 1:
                assert len(grasps["spheres"]) == len(grasps["arrows"]) == 2
        if m["topic"] == "/rope/columns":  # proto3 optional and packed, as protobufjs reads them
            step = int(msg["step"])
            if step < rec.n_transitions:
                assert msg["settle_time"] == float(rec.diagnostics["settle_time"][step])
            assert msg["left_release_pos"] == [0, 0, 0]
        if m["topic"] == "/rope/action":
            hands = [msg["left"], msg["right"]]
            step = int(msg["step"])
            np.testing.assert_array_equal([h["delta"] for h in hands],
                                          rec.delta[step].astype(np.float64))
