"""A killed ingest leaves every finished recording readable, and `--resume` completes the rest."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import write_chain

from dlo_data.ingest import IngestError, ingest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset

N_RECORDINGS = 40
CLI = [sys.executable, "-m", "dlo_data.cli"]


def _rig(root: Path, n: int = N_RECORDINGS) -> Path:
    rng = np.random.default_rng(21)
    for k in range(n):
        write_chain(root / f"collect_{k:03d}", rng, 2)
    return root


def _committed(out: Path) -> int:
    try:
        return len(json.loads((out / "manifest.json").read_text())["episodes"]["id"])
    except (OSError, ValueError, KeyError):
        return 0


def _recordings(out: Path) -> list[str]:
    m = open_dataset(out).manifest
    return [m.episode_meta[str(e)]["recording"] for e in m.episodes.id]


def test_sigkill_mid_run_then_resume_completes_without_duplicates(tmp_path):
    src, out = _rig(tmp_path / "rig"), tmp_path / "ds"
    args = [*CLI, "ingest", str(src), "--format", "tuples", "--out", str(out), "--no-progress",
            "--commit-every", "0"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": os.getcwd()})
    deadline = time.monotonic() + 60
    while _committed(out) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    assert proc.poll() is None, "ingest finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = _recordings(out)
    assert 3 <= len(first) < N_RECORDINGS
    assert validate_dataset(out).ok  # every committed recording is whole and readable
    ds = open_dataset(out)
    for e in ds.manifest.episodes.id:
        assert ds.episode(e).states.shape == (3, 70, 3)

    again = subprocess.run(args[:-2], capture_output=True, text=True)
    assert again.returncode == 2
    assert "--resume" in again.stderr and "Traceback" not in again.stderr

    res = subprocess.run([*args, "--resume"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert f"({len(first)} already committed)" in res.stdout
    done = _recordings(out)
    assert sorted(done) == [f"collect_{k:03d}" for k in range(N_RECORDINGS)]  # no duplicates
    assert done[: len(first)] == first
    assert validate_dataset(out).ok
    ds = open_dataset(out)
    assert sorted(ds.manifest.episodes.id) == list(range(N_RECORDINGS))


def test_resume_skips_committed_and_refuses_changed_recordings(tmp_path):
    src, out = _rig(tmp_path / "rig", 4), tmp_path / "ds"
    ingest(src, out, fmt="tuples")
    with pytest.raises(IngestError, match="pass --resume"):
        ingest(src, out, fmt="tuples")
    rng = np.random.default_rng(5)
    write_chain(src / "collect_004", rng, 2)  # a new recording
    write_chain(src / "collect_000", rng, 2, start=2)  # an ingested one rewritten
    s = ingest(src, out, fmt="tuples", resume=True)
    assert (s.resumed, s.recordings_ok, s.episodes) == (3, 1, 1)
    assert s.skipped and "collect_000" in s.skipped[0][0] and "changed since" in s.skipped[0][1]
    assert len(_recordings(out)) == 5 and validate_dataset(out).ok
    with pytest.raises(IngestError, match="cannot resume: .*src="):
        ingest(src / "collect_001", out, fmt="tuples", resume=True)


def test_resume_does_not_recount_a_skipped_recording(tmp_path):
    src, out = _rig(tmp_path / "rig", 2), tmp_path / "ds"
    bad = src / "collect_bad"
    bad.mkdir()
    (bad / "tuple_000.npz").write_bytes(b"not a zip")
    first = ingest(src, out, fmt="tuples")
    assert first.recordings_ok == 3 and first.episodes == 2  # the bad tuple is rejected
    s = ingest(src, out, fmt="tuples", resume=True)
    assert (s.resumed, s.recordings_ok, s.episodes) == (3, 0, 0)
    events = open_dataset(out).manifest.events
    assert events["empty_recording"]["count"] == 1
    assert events["rejected:unreadable"]["count"] == 1
