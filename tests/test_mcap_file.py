"""MCAP files written chunk by chunk (dlo_data/store/mcap_file.py) as the official readers see
them, and the file-order reader the checks use."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from dlo_data.errors import DatasetCorruptError
from dlo_data.store import mcap_shard as M
from dlo_data.store.mcap_file import iter_chunk_messages
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

mcap_reader = pytest.importorskip("mcap.reader")
stream_reader = pytest.importorskip("mcap.stream_reader")


def _shard(tmp_path: Path, n: int = 30) -> tuple[Path, list]:
    recs = [random_episode(e, 20, seed=9) for e in range(n)]
    path = tmp_path / "s.mcap"
    M.write_mcap_shard(recs, path)
    return path, recs


def test_official_readers_accept_the_layout(tmp_path: Path) -> None:
    path, recs = _shard(tmp_path)
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        header = reader.get_header()
        in_order = [m.log_time for _s, _c, m in reader.iter_messages()]
    assert header.library == "dlo-data"
    n_states = sum(r.states.shape[0] for r in recs)
    stats = summary.statistics
    # per state: points, scene, state, columns; per episode tf; per transition action
    assert stats.message_count == len(in_order) == 4 * n_states + len(recs) + sum(
        r.n_transitions for r in recs)
    assert stats.chunk_count == len(summary.chunk_indexes) > 1
    assert stats.channel_count == len(summary.channels) == 6
    assert stats.message_start_time == min(in_order) and stats.message_end_time == max(in_order)
    assert in_order == sorted(in_order)
    by_topic = {c.topic: c.id for c in summary.channels.values()}
    assert stats.channel_message_counts[by_topic["/rope/points"]] == n_states
    # the stream reader walks every record and checks the data section and summary CRCs
    records = list(stream_reader.StreamReader(io.BytesIO(path.read_bytes()),
                                              skip_magic=False, emit_chunks=False,
                                              validate_crcs=True).records)
    kinds = {type(r).__name__ for r in records}
    assert {"Header", "Schema", "Channel", "Message", "MessageIndex", "ChunkIndex",
            "Statistics", "Metadata", "MetadataIndex", "SummaryOffset", "DataEnd",
            "Footer"} <= kinds
    data_end = next(r for r in records if type(r).__name__ == "DataEnd")
    assert data_end.data_section_crc != 0
    # message indexes point at the messages they name
    with open(path, "rb") as f:
        got = list(iter_chunk_messages(f))
    assert [t for _c, t, _d in got] == in_order


def test_damaged_chunk_is_reported_not_read(tmp_path: Path) -> None:
    path, _ = _shard(tmp_path, 8)
    raw = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        ci = mcap_reader.make_reader(f).get_summary().chunk_indexes[0]
    raw[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0xFF  # inside the compressed data
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetCorruptError):
        list(M.iter_mcap_states(path))


def test_states_read_back_in_file_order(tmp_path: Path) -> None:
    path, recs = _shard(tmp_path, 12)
    got = list(M.iter_mcap_states(path))
    assert [(e, s) for e, s, _ in got] == [(r.episode_id, t) for r in recs
                                          for t in range(r.states.shape[0])]
    by_id = {r.episode_id: r for r in recs}
    for e, s, pts in got:
        np.testing.assert_array_equal(pts, by_id[e].states[s])


def test_old_point_clouds_without_ids_still_validate() -> None:
    """tests/data/old_newton_short: written by the mcap library's Writer, point clouds without
    episode ids; its MCAP twins still agree with the Parquet shards."""
    root = Path(__file__).parent / "data" / "old_newton_short"
    report = validate_dataset(root)
    assert report.ok, [str(v) for v in report.errors]
    assert sum(1 for s in report.checked for _ in [s]) > 0


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_validate_names_a_state_that_differs(tmp_path: Path, encoding: str) -> None:
    from dlo_data.store.manifest import load_manifest
    from dlo_data.store.writer import DatasetWriter

    root = tmp_path / "ds"
    recs = [random_episode(e, 5, seed=2) for e in range(4)]
    with DatasetWriter(root, source={"kind": "test"}) as w:
        w.add_many(recs)
    m = load_manifest(root)
    mc = root / m.shards[0].mcap.path
    bad = [random_episode(e, 5, seed=2) for e in range(4)]
    bad[2].states[3, 10, 0] += 0.001
    M.write_mcap_shard(bad[:3] + [random_episode(3, 4, seed=2)], mc,  # one state short too
                       encoding=encoding)
    report = validate_dataset(root)
    rules = [(v.rule, v.message, v.episode, v.step) for v in report.errors]
    assert ("mcap_agreement", "state differs from the Parquet shard", 2, 3) in rules
    assert any(r[0] == "mcap_agreement" and "states in MCAP" in r[1] for r in rules)


def test_the_writer_hashes_the_file_as_it_writes_it(tmp_path: Path) -> None:
    import hashlib

    recs = [random_episode(e, 6, seed=2) for e in range(3)]
    for encoding in ("protobuf", "json"):
        path = tmp_path / f"{encoding}.mcap"
        digest = M.write_mcap_shard(recs, path, encoding=encoding, sha256=True)
        assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
        assert M.write_mcap_shard(recs, tmp_path / "plain.mcap", encoding=encoding) is None
