"""Ingest opens only regular files and gives up on a recording that yields nothing (issue 33,
item 8).

Before: a `tuple_000.npz` symlink to /dev/zero was read without a size limit (OOM-killed at
36 s), a FIFO as a tuple or colour frame blocked ingest forever, and a 3.2 KB HDF5 declaring
`rope_state` (10^6, 70, 3) chunked and empty burned 9.5 minutes of CPU. Every run here is a
child process with a memory cap and a timeout, so a regression fails the test instead of hanging
or exhausting the machine.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from _ingest_helpers import nudge, rendered_episode, rope_state, write_chain, write_rgbd_episode

from dlo_data.ingest import IngestError, frames, ingest

CLI = [sys.executable, "-m", "dlo_data.cli", "ingest"]
LIMIT_S = 60
MEMORY_CAP = 3 << 30


def _cap_memory() -> None:  # in the child: a read without end fails, not the machine
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))


def _ingest_cli(*args: str) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    try:
        res = subprocess.run([*CLI, *args, "--no-progress"], capture_output=True, text=True,
                             timeout=LIMIT_S, preexec_fn=_cap_memory,
                             env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    except subprocess.TimeoutExpired:
        pytest.fail(f"ingest {' '.join(args)} did not end within {LIMIT_S} s")
    return res, time.monotonic() - t0


def test_a_fifo_and_a_dev_zero_symlink_among_tuples_are_refused_and_named(tmp_path):
    src = tmp_path / "collect_0"
    write_chain(src, np.random.default_rng(1), 6)
    (src / "tuple_001.npz").unlink()
    os.mkfifo(src / "tuple_001.npz")
    (src / "tuple_004.npz").unlink()
    (src / "tuple_004.npz").symlink_to("/dev/zero")
    res, _ = _ingest_cli(str(src), "--format", "tuples", "--out", str(tmp_path / "ds"), "--json")
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    doc = json.loads(res.stdout)
    assert doc["rejected"] == {"not_a_file": 2}
    assert doc["transitions"] == 4  # tuples 0, 2, 3 and 5 are kept
    example = doc["rejected_reasons"]["not_a_file"]["example"]
    assert example["file"].endswith("tuple_001.npz") and "is a FIFO" in example["message"]
    assert "symlink to /dev/zero" in res.stderr  # the per-recording report names the other


def test_a_fifo_colour_frame_is_one_rejected_frame(tmp_path):
    folder = write_rgbd_episode(tmp_path / "ep", rendered_episode())
    frame = folder / "color" / "000002.png"
    frame.unlink()
    os.mkfifo(frame)
    res, _ = _ingest_cli(str(folder), "--format", "rgbd", "--out", str(tmp_path / "ds"),
                         "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["rejected"].get("not_a_file") == 1
    assert doc["rejected_reasons"]["not_a_file"]["example"]["frame"] == 2


def test_a_fifo_rope_profile_is_one_line_exit_2(tmp_path):
    write_chain(tmp_path / "c", np.random.default_rng(2), 2)
    os.mkfifo(tmp_path / "rope.toml")
    res, _ = _ingest_cli(str(tmp_path / "c"), "--out", str(tmp_path / "ds"),
                         "--rope-profile", str(tmp_path / "rope.toml"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "rope.toml" in res.stderr and "is a FIFO" in res.stderr


def test_an_empty_chunked_rope_state_is_refused_at_once(tmp_path):
    p = tmp_path / "episode_0.hdf5"
    with h5py.File(p, "w") as f:  # a few KB declaring 10^6 states, no chunk written
        f.create_dataset("rope_state", shape=(10**6, 70, 3), dtype="f4", chunks=(1, 70, 3))
        g = f.create_group("rope_action")
        g.create_dataset("active", shape=(10**6 - 1, 2), dtype=bool, chunks=(1024, 2))
        g.create_dataset("index", shape=(10**6 - 1, 2), dtype="i8", chunks=(1024, 2))
        g.create_dataset("delta", shape=(10**6 - 1, 2, 2), dtype="f8", chunks=(1024, 2, 2))
    assert p.stat().st_size < 100_000
    res, took = _ingest_cli(str(p), "--format", "aloha-hdf5", "--out", str(tmp_path / "ds"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "/rope_state declares shape (1000000, 70, 3)" in res.stderr
    assert took < 30


def test_an_unwritten_chunked_dataset_within_the_size_bound_is_refused(tmp_path):
    p = tmp_path / "episode_0.hdf5"
    with h5py.File(p, "w") as f:
        f.create_dataset("rope_state", shape=(1000, 70, 3), dtype="f8", chunks=(10, 70, 3))
        g = f.create_group("rope_action")
        g.create_dataset("active", data=np.ones((999, 2), bool))
        g.create_dataset("index", data=np.zeros((999, 2), np.int64))
        g.create_dataset("delta", data=np.zeros((999, 2, 2)))
    with pytest.raises(IngestError, match="stores no data"):
        ingest(p, tmp_path / "ds", fmt="aloha-hdf5", strict=True)


def test_a_recording_that_yields_nothing_is_given_up_early(tmp_path, monkeypatch):
    monkeypatch.setattr(frames, "MAX_BARREN_FRAMES", 50)
    rng = np.random.default_rng(3)
    s = [rope_state(rng)]
    for _ in range(199):
        s.append(nudge(s[-1], rng))
    states = np.stack(s)
    states[:, :, 2] = -0.5  # every state half a metre under the table: nothing can be kept
    p = tmp_path / "episode_0.hdf5"
    with h5py.File(p, "w") as f:
        f.create_dataset("rope_state", data=states)
        g = f.create_group("rope_action")
        g.create_dataset("active", data=np.array([[True, False]] * 199))
        g.create_dataset("index", data=np.array([[3, 0]] * 199))
        g.create_dataset("delta", data=np.tile([[0.01, 0.0], [0.0, 0.0]], (199, 1, 1)))
    summary = ingest(p, tmp_path / "ds", fmt="aloha-hdf5")
    assert summary.episodes == 0 and summary.frames == 51  # not all 200
    assert "the first 50 frames" in summary.skipped[0][1] and "given up" in summary.skipped[0][1]
    assert summary.rejected == {"below_table": 50}


def test_a_symlink_to_a_regular_file_is_still_read(tmp_path):
    src = tmp_path / "collect_0"
    made = tmp_path / "elsewhere"
    write_chain(made, np.random.default_rng(4), 3)
    src.mkdir()
    for f in sorted(made.iterdir()):
        (src / f.name).symlink_to(f)
    assert ingest(src, tmp_path / "ds", fmt="tuples").transitions == 3


def test_the_regular_file_check_opens_nothing(tmp_path):
    """check_regular stats; a FIFO is refused without an open (which would block)."""
    from dlo_data.ingest.limits import check_regular, read_regular

    os.mkfifo(tmp_path / "f")
    for fn in (check_regular, read_regular):
        with pytest.raises(IngestError, match="is a FIFO"):
            fn(Path(tmp_path / "f"))
