"""Shared bits of the adversarial re-run (issue 33): run a command, classify its outcome.

Scratch data and results go under $DLO_ADV_DIR (default /tmp/dlo-adv); the commands run the
checkout these files are in (PYTHONPATH), not an installed copy.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TESTS = REPO / "tests"
sys.path[:0] = [str(REPO), str(TESTS)]
OUT = Path(os.environ.get("DLO_ADV_DIR", "/tmp/dlo-adv"))
OUT.mkdir(parents=True, exist_ok=True)
COUNTS = OUT / "counts.json"
ENV = {
    **os.environ,
    "PYTHONPATH": str(REPO),
    "DLO_DATA_CACHE": str(OUT / "cache"),
    "DLO_ADV_COUNTS": str(COUNTS),
}
PY = sys.executable
FAULT = str(Path(__file__).with_name("fault_cli.py"))


def workdir(name):
    """A fresh scratch folder for one class."""
    w = OUT / f"w-{name}"
    shutil.rmtree(w, ignore_errors=True)
    w.mkdir(parents=True)
    return w


def cli(args, timeout=90, env=None):
    """(rc, stdout, stderr, hung) of `dlo-data ARGS`."""
    return run([PY, "-m", "dlo_data.cli", *map(str, args)], timeout, env)


def faulted(fn, at, code, args, timeout=90):
    return run([PY, FAULT, fn, str(at), code, *map(str, args)], timeout)


def run(cmd, timeout=90, env=None):
    time.monotonic()
    try:
        p = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            timeout=timeout,
            env=env or ENV,
            start_new_session=True,
        )
        return p.returncode, p.stdout, p.stderr, False
    except subprocess.TimeoutExpired as e:
        return None, str(e.stdout or ""), str(e.stderr or ""), True


def counts(args):
    """Calls of each patched os function in a clean run of `dlo-data ARGS`."""
    rc, so, se, hung = run([PY, FAULT, "count", "0", "EIO", *map(str, args)])
    assert rc == 0, se[-2000:]
    return json.loads(COUNTS.read_text())


class Table:
    def __init__(self, name):
        self.name = name
        self.rows = []  # (case, outcome, note)

    def add(self, case, outcome, note=""):
        assert outcome in ("handled", "traceback", "hang", "silent_wrong", "lost"), outcome
        self.rows.append((case, outcome, note))
        if outcome != "handled":
            print(f"  !! {case}: {outcome} {note[:300]}", flush=True)

    def summary(self):
        c = {
            k: sum(1 for r in self.rows if r[1] == k)
            for k in ("handled", "traceback", "hang", "silent_wrong", "lost")
        }
        return {"class": self.name, "cases": len(self.rows), **c}

    def save(self):
        s = self.summary()
        (OUT / f"result-{self.name}.json").write_text(
            json.dumps({"summary": s, "rows": self.rows}, indent=1)
        )
        print(json.dumps(s), flush=True)
        return s


def one_line_error(rc, se):
    """A refusal as promised: exit 2 (or 1 for validate-like), one 'error:' line, no traceback."""
    lines = [ln for ln in se.strip().splitlines() if ln.strip()]
    return (
        rc in (1, 2)
        and "Traceback" not in se
        and len(lines) >= 1
        and any(ln.startswith("error:") for ln in lines)
    )


def leftovers(folder):
    """Work, aside and lock files beside the outputs, and temporaries anywhere inside them."""
    top = [
        p.name
        for p in Path(folder).iterdir()
        if p.name.startswith((".tmp-", ".old-")) or p.name.endswith(".lock")
    ]
    inner = [str(p.relative_to(folder)) for p in Path(folder).rglob(".tmp-*")]
    return sorted(set(top) | set(inner))
