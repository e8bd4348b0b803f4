"""A pool worker whose parent died while it was still starting ends at once (issue 33 item 9,
found again by the adversarial re-run: `ingest --workers 2` SIGKILLed within a second of
starting left both spawn workers and the resource tracker alive)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

from dlo_data.jobs import die_with_parent


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_worker_whose_parent_is_already_gone_exits() -> None:
    code = textwrap.dedent(f"""
        from dlo_data.jobs import die_with_parent
        die_with_parent({_dead_pid()})
        print("still running")
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert res.returncode == 1 and "still running" not in res.stdout, (res.stdout, res.stderr)


def test_a_worker_of_another_live_parent_is_left_alone() -> None:
    """A fork server's worker: `parent` alive but not its parent; this process goes on."""
    die_with_parent(os.getpid())
