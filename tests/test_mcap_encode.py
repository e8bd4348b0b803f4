"""The MCAP twin's fast encoder against its definition, read with the independent `mcap` reader.

`write_mcap_shard` builds its JSON messages as numpy byte columns and writes chunks itself
(dlo_data/store/json_columns.py, dlo_data/store/mcap_file.py); `reference_messages` builds the
same documents one dict at a time. Every message read back by `mcap.reader` (CRCs validated)
must parse to exactly the reference document, at the same log time and sequence, for odd
shapes too (both hands, none, negative and large coordinates, the fallback encoder).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dlo_data.records import EpisodeRecord
from dlo_data.store import json_columns as J
from dlo_data.store import mcap_shard as M
from dlo_data.synthetic import random_episode

mcap_reader = pytest.importorskip("mcap.reader")


def _episode(e: int, t: int = 6, *, scale: float = 1.0, seed: int = 0) -> EpisodeRecord:
    rec = random_episode(e, t, seed=seed + e, rope_id=f"rope-{e % 3}")
    states = (rec.states * scale).astype(np.float32)
    states[0, 0] = [-0.000004, 0.1, -0.12345]  # rounds to -0.0, a one-decimal and 5 decimals
    active = rec.active.copy()
    active[0] = [True, True]
    active[1] = [False, False]
    active[2] = [False, True]
    active[3] = [True, False]
    index = rec.index.copy()
    index[0] = [3, 60]
    return EpisodeRecord.from_actions(
        rec.episode_id, states, active, index, rec.delta, source=rec.source,
        rope_id=rec.rope_id, recipe_id='odd "quoted" recipe', timestamps=rec.timestamps)


def _reference(records, starts=None) -> dict:
    out = {}
    for rec in records:
        if starts is None:
            log = M._log_times(rec, M.episode_start_s(rec.episode_id),
                               M.EPISODE_SLOT_S - M.EPISODE_GAP_S)
        else:
            log = M._log_times(rec, float(starts[rec.episode_id]), None)
        for t, docs in enumerate(M.reference_messages(rec, log)):
            for topic, doc in docs.items():
                out[(topic, int(log[t]))] = (t, doc)
    return out


def _read(path: Path) -> list:
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f, validate_crcs=True)
        return [(ch.topic, schema.name, msg.log_time, msg.sequence, json.loads(msg.data))
                for schema, ch, msg in reader.iter_messages()]


def _assert_same_as_reference(path: Path, records, starts=None) -> None:
    ref = _reference(records, starts)
    got = _read(path)
    assert len(got) == len(ref)
    for topic, _schema, log_time, seq, doc in got:
        t, want = ref.pop((topic, log_time))
        assert seq == t
        assert doc == want, (topic, log_time)
    assert not ref


def test_fast_encoder_writes_the_reference_documents(tmp_path: Path) -> None:
    recs = [_episode(e) for e in range(7)]
    path = tmp_path / "a.mcap"
    M.write_mcap_shard(recs, path, encoding="json")
    _assert_same_as_reference(path, recs)


def test_large_coordinates_and_packed_starts(tmp_path: Path) -> None:
    """|x| >= 10 m leaves the packed 8-byte numbers (byte columns instead); a release's
    packed clock; several batches and chunks in one file."""
    recs = [_episode(e, t=40, scale=(60.0 if e == 2 else 1.0)) for e in range(60)]
    starts, _ = M.packed_starts(recs, 5.0)
    path = tmp_path / "b.mcap"
    M.write_mcap_shard(recs, path, starts, encoding="json")
    _assert_same_as_reference(path, recs, starts)
    with open(path, "rb") as f:
        summary = mcap_reader.make_reader(f).get_summary()
    assert len(summary.chunk_indexes) > 2
    assert summary.statistics.message_count == sum(
        3 * r.states.shape[0] + 1 + r.n_transitions for r in recs)


def test_reference_encoder_for_what_columns_cannot_hold(tmp_path: Path) -> None:
    """Coordinates beyond the fixed-point range go through json.dumps; same documents."""
    recs = [_episode(0), _episode(1, scale=2e7)]
    path = tmp_path / "c.mcap"
    M.write_mcap_shard(recs, path, encoding="json")
    _assert_same_as_reference(path, recs)


def test_output_is_the_same_for_any_number_of_threads(tmp_path: Path) -> None:
    recs = [_episode(e, t=30) for e in range(80)]
    one, four = tmp_path / "1.mcap", tmp_path / "4.mcap"
    M.write_mcap_shard(recs, one, workers=1, encoding="json")
    M.write_mcap_shard(recs, four, workers=4, encoding="json")
    assert one.read_bytes() == four.read_bytes()


def test_foxglove_content(tmp_path: Path) -> None:
    """What Foxglove draws: schemas by name, the line strip through the state, a sphere and
    an arrow per active hand, the exact float32 state in the point cloud."""
    import base64

    rec = _episode(4)
    path = tmp_path / "d.mcap"
    M.write_mcap_shard([rec], path, encoding="json")
    got = _read(path)
    names = {topic: schema for topic, schema, *_ in got}
    assert names == {"/rope/points": "foxglove.PointCloud", "/rope/scene": "foxglove.SceneUpdate",
                     "/tf": "foxglove.FrameTransform", "/rope/state": "dlo_data.RopeState",
                     "/rope/action": "dlo_data.BimanualAction"}
    scenes = {doc["step"]: doc for topic, _, _, _, doc in got if topic == "/rope/scene"}
    points = {doc["step"]: doc for topic, _, _, _, doc in got if topic == "/rope/points"}
    for step, doc in scenes.items():
        rope, grasps = doc["entities"]
        strip = np.array([[p["x"], p["y"], p["z"]] for p in rope["lines"][0]["points"]])
        np.testing.assert_allclose(strip, rec.states[step], atol=5e-6 + 1e-9)
        n_active = int(rec.active[step].sum()) if step < rec.n_transitions else 0
        assert len(grasps["arrows"]) == len(grasps["spheres"]) == n_active
        pts = np.frombuffer(base64.b64decode(points[step]["data"]), "<f4").reshape(-1, 3)
        np.testing.assert_array_equal(pts, rec.states[step])
    assert scenes[0]["entities"][1]["spheres"][1]["color"]["r"] == pytest.approx(0xC0 / 255)


def test_json_columns_numbers() -> None:
    """The columns parse back to exactly the rounded values, json.dumps's ints and reprs."""
    rng = np.random.default_rng(3)
    v = np.concatenate([rng.normal(0, 3, 5000), [0.0, -0.0, 9.999994, -9.999996, 1e-5,
                                                  -4e-6, 123456.789, 5e-6, -5e-6, 1.5e-5]])

    def texts(col: np.ndarray, pad: bytes = b"") -> list:
        return [bytes(r).replace(b"\0", pad) for r in col.reshape(len(v), -1)]

    for d in (1, 5, 9):
        for pad in (b"", b" "):  # unused width dropped, or as JSON whitespace
            got = [json.loads(t) for t in texts(J.fixed(v, d), pad)]
            assert got == np.round(v, d).tolist()
    packed = J.fixed8(v[np.abs(v) < 9.9999], 5)
    assert packed is not None
    as_text = [bytes(x).replace(b"\0", b"") for x in packed.view(np.uint8).reshape(-1, 8)]
    assert [json.loads(t) for t in as_text] == np.round(v[np.abs(v) < 9.9999], 5).tolist()
    assert J.fixed8(np.array([10.0]), 5) is None
    ints = np.array([0, 7, -7, 10, 1234567890123, -(2**40)])
    for pad in (b"", b" "):
        assert [json.loads(bytes(r).replace(b"\0", pad)) for r in J.integers(ints)] == \
            ints.tolist()
    assert [bytes(r).replace(b"\0", b"").decode() for r in J.reprs(v[:50])] == \
        [json.dumps(x) for x in v[:50].tolist()]
    signed = J.reprs(np.array([0.0, -0.0, 2.5, 0.0, -0.0]))  # repeated values, sign of zero
    assert [bytes(r).replace(b"\0", b"") for r in signed] == [b"0.0", b"-0.0", b"2.5", b"0.0",
                                                              b"-0.0"]
