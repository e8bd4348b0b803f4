"""One writer per dataset folder: a second writer refuses, naming the first; kill -9 frees it."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import write_chain

from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DloDataError
from dlo_data.store.layout import WRITER_LOCK
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

REPO = Path(__file__).resolve().parents[1]

# Commits episodes 0..2, then (optionally) forks a child that outlives it, says so, and waits.
_HOLDER = textwrap.dedent("""
    import os, sys, time
    from dlo_data import DatasetWriter
    from dlo_data.synthetic import random_episode
    w = DatasetWriter(sys.argv[1], source={"kind": "test"})
    for e in range(3):
        w.add(random_episode(e, t=4, seed=0))
    w.commit()
    w.add(random_episode(3, t=4, seed=0))  # buffered, never committed: lost with the kill
    ready_r, ready_w = os.pipe()
    child = os.fork() if sys.argv[2] == "fork" else 0
    if child == 0 and sys.argv[2] == "fork":
        os.write(ready_w, b"1")  # fork's at-fork hooks have run in this child by now
        time.sleep(60)
        os._exit(0)
    if child:
        os.read(ready_r, 1)  # the child has dropped its copy of the lock before we report it
    print(child, flush=True)  # the forked child's pid, or 0
    time.sleep(60)
""")


def _start_holder(root: Path, fork: bool = False) -> tuple[subprocess.Popen, int]:
    """A writer process holding `root`, and the pid of its forked child (0 without)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(root), "fork" if fork else "-"],
                         stdout=subprocess.PIPE, text=True, env=env)
    line = p.stdout.readline()  # the lock is held and episodes 0..2 committed
    assert line, "holder did not start"
    return p, int(line)


def test_second_writer_refuses_naming_the_first(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        w.add(random_episode(0, t=4))
        with pytest.raises(DloDataError) as err:
            DatasetWriter(root, resume=True)
        msg = str(err.value)
        assert "another writer" in msg and f"pid {os.getpid()}" in msg
        assert socket.gethostname() in msg and str(root) in msg and "\n" not in msg
        holder = json.loads((root / WRITER_LOCK).read_text())
        assert holder["pid"] == os.getpid() and holder["started"]
    # the first closed: the lock is free and its file gone (no stale holder, no empty file)
    assert not (root / WRITER_LOCK).exists()
    with DatasetWriter(root, resume=True) as w2:
        w2.add(random_episode(1, t=4))
    assert list(open_dataset(root).episode_ids) == [0, 1]
    assert validate_dataset(root).ok


def test_a_failed_writer_gives_the_lock_back(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        w.add(random_episode(0, t=4))
    with pytest.raises(DloDataError, match="already exists"):
        DatasetWriter(root)  # no resume: refused, and must not keep the lock
    with pytest.raises(ValueError):
        with DatasetWriter(root, resume=True):
            raise ValueError("boom")
    DatasetWriter(root, resume=True).close()


def test_cli_refuses_a_second_writer_and_kill_9_leaves_no_stale_lock(tmp_path):
    root = tmp_path / "ds"
    src = tmp_path / "rig"
    write_chain(src / "collect_000", np.random.default_rng(1), 4)
    holder, _ = _start_holder(root)
    try:
        res = subprocess.run(
            [sys.executable, "-m", "dlo_data.cli", "ingest", str(src), "--format", "tuples",
             "--out", str(root), "--no-progress"],
            capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
        assert res.returncode == 2, res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
        assert "another writer" in lines[0] and f"pid {holder.pid} on" in lines[0], lines[0]
        assert "dlo_data" in lines[0] or "-c" in lines[0]  # the holder's command line
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    # killed mid-run: the kernel dropped its flock; a resumed writer gets the folder at once
    with DatasetWriter(root, resume=True) as w:
        assert w.committed_episode_ids == {0, 1, 2}  # episode 3 was never committed
        w.add(random_episode(3, t=4, seed=0))
    assert list(open_dataset(root).episode_ids) == [0, 1, 2, 3]
    assert validate_dataset(root).ok


def test_a_forked_child_does_not_keep_its_dead_parents_lock(tmp_path):
    root = tmp_path / "ds"
    holder, child = _start_holder(root, fork=True)
    try:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
        os.kill(child, 0)  # the child (a stand-in for a pool worker) is still alive
        DatasetWriter(root, resume=True).close()
    finally:
        try:
            os.kill(child, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_closed_writer_leaves_no_lock_file_and_a_second_open_waits_on_the_live_one(tmp_path):
    """The lock file goes with its holder (issue 36: an empty .writer.lock stayed in every
    dataset); while held, a second writer is refused; once released, a new writer gets it."""
    from dlo_data.errors import DloDataError
    from dlo_data.store.layout import WRITER_LOCK
    from dlo_data.store.lock import FolderLock

    root = tmp_path / "ds"
    with DatasetWriter(root) as w:
        w.add(random_episode(0, t=4, seed=0))
        assert (root / WRITER_LOCK).is_file()
        with pytest.raises(DloDataError, match="another writer"):
            FolderLock(root).acquire()
    assert not (root / WRITER_LOCK).exists()
    assert validate_dataset(root).ok
    with DatasetWriter(root, resume=True) as w:  # the next writer takes the folder at once
        w.add(random_episode(1, t=4, seed=1))
    assert not (root / WRITER_LOCK).exists()
