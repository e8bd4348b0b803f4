"""Bad input and faults: validate names each one, open_dataset raises the same message."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DloDataError, InvalidRecordError, SchemaVersionError
from dlo_data.store.atomic import sha256_file
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset


def _make(root: Path, n_shards: int = 2, per_shard: int = 3) -> Path:
    with DatasetWriter(root, source={"kind": "test"}) as w:
        e = 0
        for _ in range(n_shards):
            for _ in range(per_shard):
                w.add(random_episode(e, t=5, seed=1))
                e += 1
            w.commit()
    return root


def _rules(report) -> set[str]:
    return {v.rule for v in report.errors}


def _assert_open_raises_same(root: Path, report, **kw) -> None:
    first = report.errors[0]
    with pytest.raises(DloDataError) as err:
        open_dataset(root, **kw)
    assert first.message.split(" (")[0] in str(err.value)
    assert first.file in str(err.value)


def test_truncated_parquet_shard(tmp_path):
    root = _make(tmp_path / "ds")
    shard = root / "data" / "shard-00001.parquet"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    report = validate_dataset(root)
    assert not report.ok
    assert {"file_size", "parquet_footer"} <= _rules(report)
    assert any(v.file == "data/shard-00001.parquet" for v in report.errors)
    _assert_open_raises_same(root, report)


def test_flipped_byte_in_mcap_shard(tmp_path):
    root = _make(tmp_path / "ds")
    shard = root / "mcap" / "shard-00000.mcap"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    report = validate_dataset(root)
    assert "file_sha256" in _rules(report)
    assert any(v.file == "mcap/shard-00000.mcap" for v in report.errors)
    _assert_open_raises_same(root, report, verify="full")


def test_deleted_shard(tmp_path):
    root = _make(tmp_path / "ds")
    (root / "data" / "shard-00000.parquet").unlink()
    report = validate_dataset(root)
    assert "file_missing" in _rules(report)
    _assert_open_raises_same(root, report)


def test_extra_unknown_file(tmp_path):
    root = _make(tmp_path / "ds")
    (root / "data" / "notes.txt").write_text("hello")
    report = validate_dataset(root)
    assert _rules(report) == {"file_extra"}
    assert report.errors[0].file == "data/notes.txt"
    _assert_open_raises_same(root, report)


def test_manifest_names_missing_shard(tmp_path):
    root = _make(tmp_path / "ds")
    m = json.loads((root / "manifest.json").read_text())
    ghost = dict(m["shards"][0], id=9)
    ghost["parquet"] = dict(ghost["parquet"], path="data/shard-00009.parquet")
    ghost["mcap"] = None
    m["shards"].append(ghost)
    (root / "manifest.json").write_text(json.dumps(m))
    report = validate_dataset(root)
    assert any(v.rule == "file_missing" and v.file == "data/shard-00009.parquet"
               for v in report.errors)
    _assert_open_raises_same(root, report)


def test_shard_of_newer_major_schema(tmp_path):
    root = _make(tmp_path / "ds")
    path = root / "data" / "shard-00001.parquet"
    table = pq.read_table(path)
    meta = dict(table.schema.metadata)
    meta[b"dlo_data.schema_version"] = b"2.0"
    pq.write_table(table.replace_schema_metadata(meta), path)
    m = json.loads((root / "manifest.json").read_text())
    m["shards"][1]["parquet"].update(bytes=path.stat().st_size, sha256=sha256_file(path))
    del m["shards"][1]["footer_crc32"]  # rewritten by plain pyarrow: no read checksums
    (root / "manifest.json").write_text(json.dumps(m))
    report = validate_dataset(root)
    assert _rules(report) == {"schema_version"}
    assert "2.0" in report.errors[0].message and "2.x" in report.errors[0].message
    with pytest.raises(SchemaVersionError, match="schema 2.x"):
        open_dataset(root)


def test_manifest_of_newer_major_schema_refused(tmp_path):
    root = _make(tmp_path / "ds", n_shards=1)
    m = json.loads((root / "manifest.json").read_text())
    m["schema_version"] = "3.1"
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(SchemaVersionError, match="reads schema 1.x.*schema 3.x"):
        open_dataset(root)
    assert not validate_dataset(root).ok


def test_older_minor_version_accepted(tmp_path):
    root = _make(tmp_path / "ds", n_shards=1)
    m = json.loads((root / "manifest.json").read_text())
    m["schema_version"] = "1.0"
    (root / "manifest.json").write_text(json.dumps(m))
    assert open_dataset(root).n_episodes == 3


_KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import dlo_data.store.shard_sink as S
    import dlo_data.store.writer as W
    from dlo_data.synthetic import random_episode
    real = S.write_mcap_shard  # the store's one shard sink writes every MCAP twin
    def slow(records, path, starts=None, **kw):
        real(records, path, starts, **kw)
        if records[0].episode_id >= 6:          # the third shard: stop mid-commit
            Path(sys.argv[2]).write_text("ready")
            time.sleep(60)
    S.write_mcap_shard = slow
    w = W.DatasetWriter(sys.argv[1], source={"kind": "test"})
    for e in range(9):
        w.add(random_episode(e, t=5, seed=1))
        if e % 3 == 2:
            w.commit()
    """
)


def test_sigkill_mid_shard_keeps_committed_data(tmp_path):
    root = tmp_path / "ds"
    ready = tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(root), str(ready)])
    deadline = time.time() + 60
    while not ready.exists():
        assert proc.poll() is None, "writer exited early"
        assert time.time() < deadline
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # A partial shard exists only under a temporary name; committed data is intact.
    finals = sorted(p.name for p in (root / "data").iterdir() if not p.name.startswith(".tmp"))
    assert finals == ["shard-00000.parquet", "shard-00001.parquet"]
    assert not (root / "data" / "shard-00002.parquet").exists()
    assert any(p.name.startswith(".tmp-") for p in (root / "mcap").iterdir())
    report = validate_dataset(root)
    assert report.ok, [str(v) for v in report.errors]
    assert {v.rule for v in report.warnings} == {"leftover_tmp"}
    ds = open_dataset(root)
    assert sorted(ds.episode_ids.tolist()) == list(range(6))
    # Resuming cleans up and finishes.
    with DatasetWriter(root, resume=True) as w:
        for e in range(9):
            if e not in w.committed_episode_ids:
                w.add(random_episode(e, t=5, seed=1))
    report = validate_dataset(root)
    assert report.ok and not report.warnings
    assert open_dataset(root).n_episodes == 9


@pytest.mark.parametrize(
    "mutate, rule",
    [
        (lambda r: r.states.__setitem__((2, 5, 0), np.nan), "finite"),
        (lambda r: setattr(r, "states", r.states[:, :60]), "shape"),
        (lambda r: (r.active.__setitem__((1, 1), False), r.delta.__setitem__((1, 1), [40.0, 0.0]))
         , "idle_hand"),
        (lambda r: (r.active.__setitem__((0, 0), True), r.index.__setitem__((0, 0), 70)),
         "action_index"),
        (lambda r: (r.active.__setitem__((0, 0), True), r.delta.__setitem__((0, 0), [0.1, 0.0])),
         "delta_bounds"),
        (lambda r: r.states.__setitem__((3, slice(None), 2), -0.02), "below_table"),
    ],
    ids=["nan", "wrong_shape", "far_idle_target", "index_out_of_range", "delta_too_big",
         "below_table"],
)
def test_writer_refuses_bad_records_and_writes_nothing(tmp_path, mutate, rule):
    root = tmp_path / "ds"
    rec = random_episode(0, t=5, seed=3)
    mutate(rec)
    w = DatasetWriter(root, source={"kind": "test"})
    with pytest.raises(InvalidRecordError, match=rule) as err:
        w.add(rec)
    assert "episode 0" in str(err.value) and str(root) in str(err.value)
    w.close()
    assert not list((root / "data").iterdir())
    assert json.loads((root / "manifest.json").read_text())["shards"] == []


def test_writer_refuses_existing_dataset_without_resume(tmp_path):
    root = _make(tmp_path / "ds", n_shards=1)
    with pytest.raises(DloDataError, match="already exists"):
        DatasetWriter(root)


def test_bimanual_gap_checked(tmp_path):
    rec = random_episode(0, t=5, seed=3)
    rec.active[2] = [True, True]
    rec.index[2] = [10, 15]
    rec.delta[2] = [[0.01, 0.0], [0.0, 0.01]]
    with pytest.raises(InvalidRecordError, match="bimanual_gap"):
        DatasetWriter(tmp_path / "ds").add(rec)
