"""Class 2 part (SIGKILL of a parent with workers): ingest --workers 2 and release -j 2
killed mid-run; every worker must end within 15 s; a resume / re-run loses nothing."""

from __future__ import annotations

import os
import signal
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np
from _ingest_helpers import write_chain
from _release_helpers import write_sim_input
from common import ENV, PY, Table, cli, leftovers, workdir

from dlo_data.release.verify import verify_release
from dlo_data.store.manifest import load_manifest
from dlo_data.validate import validate_dataset

warnings.simplefilter("ignore")

W = workdir("kill2")
RIG = W / "rig"
rng = np.random.default_rng(9)
for k in range(40):
    write_chain(RIG / f"collect_{k:03d}", rng, 2)
SIM = write_sim_input(W / "sim", 40, 3)
t = Table("sigkill-workers")


def descendants(pid):
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            kids = []
        out += [int(k) for k in kids]
        todo += [int(k) for k in kids]
    return out


def alive(pids):
    res = []
    for p in pids:
        try:
            st = Path(f"/proc/{p}/stat").read_text().split()[2]
            if st != "Z":
                res.append(p)
        except OSError:
            pass
    return res


def kill_run(case, args, wait_kids, after):
    p = subprocess.Popen(
        [PY, "-m", "dlo_data.cli", *map(str, args)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=ENV,
    )
    deadline = time.monotonic() + 60
    kids = []
    while time.monotonic() < deadline and p.poll() is None:
        kids = descendants(p.pid)
        if len(kids) >= wait_kids:
            break
        time.sleep(0.05)
    time.sleep(after)
    kids = sorted(set(kids) | set(descendants(p.pid)))
    if p.poll() is not None:
        t.add(case, "handled", "finished before the kill (not a kill case)")
        return False
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    t0 = time.monotonic()
    while alive(kids) and time.monotonic() - t0 < 15:
        time.sleep(0.1)
    left = alive(kids)
    if left:
        t.add(case, "hang", f"{len(left)} of {len(kids)} workers alive 15 s after the kill")
        for k in left:
            os.kill(k, signal.SIGKILL)
        return False
    return time.monotonic() - t0, len(kids)


for i in range(6):
    out = W / f"DS{i}"
    args = [
        "ingest",
        RIG,
        "--format",
        "tuples",
        "--out",
        out,
        "--no-progress",
        "--workers",
        "2",
        "--commit-every",
        "0",
    ]
    r = kill_run(f"ingest --workers 2 SIGKILL #{i}", args, 2, 0.5 + 0.4 * i)
    if not r:
        continue
    dt, n = r
    rc, so, se, hung = cli(
        args + (["--resume"] if (out / "manifest.json").exists() else []), timeout=300
    )
    ok = (
        rc == 0
        and sorted(load_manifest(out).episodes.id) == list(range(40))
        and validate_dataset(out).ok
    )
    t.add(
        f"ingest --workers 2 SIGKILL #{i}",
        "handled" if ok else "lost",
        f"{n} workers gone in {dt:.1f} s; resume {'ok' if ok else se[-200:]}",
    )
for i in range(4):
    out = W / f"REL{i}"
    args = ["release", SIM, "--out", out, "--no-figures", "-j", "2", "--shard-mb", "1"]
    r = kill_run(f"release -j 2 SIGKILL #{i}", args, 2, 0.3 * i)
    if not r:
        continue
    dt, n = r
    if out.exists():  # killed after its publish: the release must be whole (its lock file
        # may stay: the next build of this output takes it over, docs/reliability.md)
        ok, se = verify_release(out).ok, "published before the kill, fails verify"
        ok = ok and not [x for x in leftovers(W) if x.endswith(f"-REL{i}")]
        t.add(
            f"release -j 2 SIGKILL #{i}",
            "handled" if ok else "lost",
            f"{n} workers gone in {dt:.1f} s; published before the kill, whole",
        )
        continue
    else:  # killed before: a re-run builds it and removes the killed one's work folder
        rc, so, se, hung = cli(args, timeout=300)
        ok = rc == 0 and verify_release(out).ok
    mine = [x for x in leftovers(W) if x.endswith(f"-REL{i}") or x == f".REL{i}.lock"]
    ok = ok and not mine
    t.add(
        f"release -j 2 SIGKILL #{i}",
        "handled" if ok else "lost",
        f"{n} workers gone in {dt:.1f} s; re-run {'ok' if ok else se[-200:] + str(mine)}",
    )
t.save()
