"""`ingest --workers N`: the spawn workers end with their parent (issue 33, item 9).

A SIGKILLed ingest used to leave its two spawn workers and the resource tracker alive for more
than 15 minutes, holding the caller's stdout/stderr (24 of 24 kills).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _ingest_helpers import write_chain

SLOW_HOOK = '''
import time

def slow(fields, state):
    time.sleep(0.3)  # a slow rig hook: the workers are busy when the parent is killed
    return {"left_active": True, "left_index": 3, "left_delta": [0.01, 0.0]}
'''


def _children(pid: int) -> set[int]:
    """Processes whose parent is `pid` (from /proc/*/stat)."""
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_a_killed_ingest_leaves_no_worker_behind(tmp_path):
    rng = np.random.default_rng(9)
    src = tmp_path / "src"
    for r in range(6):
        write_chain(src / f"collect_{r}", rng, 8)
    hook = tmp_path / "slow_hook.py"
    hook.write_text(SLOW_HOOK)
    proc = subprocess.Popen(
        [sys.executable, "-m", "dlo_data.cli", "ingest", str(src), "--format", "tuples",
         "--out", str(tmp_path / "ds"), "--workers", "2", "--no-progress",
         "--action-hook", f"{hook}:slow"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    kids: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(kids) < 3:  # 2 workers + resource tracker
            kids |= _children(proc.pid)
            time.sleep(0.1)
        assert len(kids) >= 2, f"the ingest never started its workers ({kids})"
        time.sleep(1.0)  # the workers are inside the slow hook now
        assert proc.poll() is None, "the ingest finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        for _ in range(100):
            if not any(_alive(k) for k in kids):
                break
            time.sleep(0.1)
        left = sorted(k for k in kids if _alive(k))
        assert not left, f"processes of the killed ingest outlived it: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for k in kids:  # what this test started, should the fix fail
            if _alive(k):
                os.kill(k, signal.SIGKILL)
