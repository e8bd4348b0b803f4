"""Class 4 (concurrency): two builds of one output, two writers, upgrade against a writer,
readers under a live writer."""

from __future__ import annotations

import os
import subprocess
import threading
import warnings

import numpy as np
from _ingest_helpers import write_chain
from _release_helpers import write_sim_input
from common import ENV, PY, Table, cli, leftovers, one_line_error, workdir

from dlo_data import open_dataset
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.verify import verify_release
from dlo_data.store.manifest import load_manifest
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

warnings.simplefilter("ignore")

W = workdir("concur")
SIM = write_sim_input(W / "sim", 8, 3)
RIG = W / "rig"
rng = np.random.default_rng(5)
for k in range(8):
    write_chain(RIG / f"collect_{k:03d}", rng, 2)
t = Table("concurrency")


def popen(args):
    return subprocess.Popen(
        [PY, "-m", "dlo_data.cli", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )


def both(a, b, timeout=180):
    pa, pb = popen(a), popen(b)
    out = []
    for p in (pa, pb):
        try:
            so, se = p.communicate(timeout=timeout)
            out.append((p.returncode, so, se))
        except subprocess.TimeoutExpired:
            p.kill()
            out.append((None, "", "hang"))
    return out


def rel_args(out, v, over=False):
    return [
        "release",
        SIM,
        "--out",
        out,
        "--no-figures",
        "-j",
        "1",
        "--name",
        "c",
        "--version",
        v,
    ] + (["--overwrite"] if over else [])


def judge_pair(case, res, out, check):
    if any(r[0] is None for r in res):
        return t.add(case, "hang")
    if any("Traceback" in r[2] for r in res):
        return t.add(case, "traceback", [r[2][-300:] for r in res])
    for rc, _so, se in res:
        if rc != 0 and not one_line_error(rc, se):
            return t.add(case, "traceback", se[-300:])
    t.add(case, *check(res))


for i in range(6):  # neither with --overwrite: exactly one may win
    out = W / f"REL{i}"

    def chk(res, out=out):
        wins = [k for k, r in enumerate(res) if r[0] == 0]
        if len(wins) != 1:
            return "silent_wrong", f"{len(wins)} exited 0"
        if not verify_release(out).ok:
            return "lost", "release fails verify"
        v = load_manifest(out).source["version"]
        return (
            ("handled", f"winner {v}")
            if v == f"{wins[0] + 1}.0"
            else ("silent_wrong", f"winner said {wins[0] + 1}.0, disk holds {v}")
        )

    judge_pair(
        f"two releases, one output #{i}", both(rel_args(out, "1.0"), rel_args(out, "2.0")), out, chk
    )
for i in range(3):  # both with --overwrite onto an old release
    out = W / f"RELO{i}"
    build_release([SIM], out, ReleaseOptions(name="c", version="0.1", figures=False, jobs=1))

    def chk(res, out=out):
        wins = {f"{k + 1}.0" for k, r in enumerate(res) if r[0] == 0}
        if not verify_release(out).ok:
            return "lost", "release fails verify"
        v = load_manifest(out).source["version"]
        if not wins:
            return ("handled", "both refused, old kept") if v == "0.1" else ("silent_wrong", v)
        return (
            ("handled", f"{sorted(wins)} won, disk {v}")
            if v in wins
            else ("silent_wrong", f"disk {v}, winners {wins}")
        )

    judge_pair(
        f"two release --overwrite #{i}",
        both(rel_args(out, "1.0", True), rel_args(out, "2.0", True)),
        out,
        chk,
    )
    left = leftovers(W)
    if left:
        t.add(f"leftovers after overwrite pair #{i}", "lost", str(left))
for i in range(3):  # two exports into one folder
    out = W / f"EXP{i}"

    def chk(res, out=out):
        wins = [k for k, r in enumerate(res) if r[0] == 0]
        return (
            ("handled", "one export")
            if len(wins) == 1 and out.exists()
            else ("silent_wrong", f"{len(wins)} exited 0")
        )

    judge_pair(
        f"two exports #{i}",
        both(["export", SIM, "--out", out], ["export", SIM, "--out", out]),
        out,
        chk,
    )
for i in range(3):  # two ingests into one dataset
    out = W / f"DS{i}"
    args = ["ingest", RIG, "--format", "tuples", "--out", out, "--no-progress"]

    def chk(res, out=out):
        wins = [k for k, r in enumerate(res) if r[0] == 0]
        if len(wins) != 1:
            return "silent_wrong", f"{len(wins)} exited 0"
        m = load_manifest(out)
        if sorted(m.episodes.id) != list(range(8)) or not validate_dataset(out).ok:
            return "lost", f"{sorted(m.episodes.id)}"
        return "handled", "one ingest, 8 episodes"

    judge_pair(f"two ingests, one --out #{i}", both(args, args), out, chk)
# upgrade against a writer, twice, and two upgrades at once
for i in range(2):
    ds = W / f"UP{i}"
    with DatasetWriter(ds, source={"kind": "test"}, checksums=False) as w:
        for e in range(4):
            w.add(random_episode(e, t=3, seed=2))
    keep = {int(e): open_dataset(ds).episode(int(e)).states.copy() for e in range(4)}
    w = DatasetWriter(ds, resume=True)
    for e in range(4, 6):
        w.add(random_episode(e, t=3, seed=2))
    rc, so, se, hung = cli(["upgrade", ds, "-j", "1"])
    w.close()
    ok = (
        rc == 2
        and one_line_error(rc, se)
        and validate_dataset(ds).ok
        and sorted(load_manifest(ds).episodes.id) == list(range(6))
    )
    t.add(
        f"upgrade while a writer holds the folder #{i}",
        "handled" if ok else "lost",
        se.strip()[:150],
    )
    res = both(["upgrade", ds, "-j", "1"], ["upgrade", ds, "-j", "1"])

    def chk(res, ds=ds, keep=keep):
        if not validate_dataset(ds).ok:
            return "lost", "fails validate"
        d = open_dataset(ds)
        if any(not np.array_equal(d.episode(e).states, s) for e, s in keep.items()):
            return "silent_wrong", "states changed"
        return "handled", f"{sum(r[0] == 0 for r in res)} succeeded"

    judge_pair(f"two upgrades of one dataset #{i}", res, ds, chk)
# the torch snapshot: a commit between TransitionDataset() and its first access
try:
    from dlo_data.torch_data import TransitionDataset

    ds = W / "TD"
    with DatasetWriter(ds, source={"kind": "test"}) as w:
        for e in range(3):
            w.add(random_episode(e, t=4, seed=2))
    os.environ["DLO_DATA_CACHE"] = str(W / "cache")
    td = TransitionDataset(ds)
    with DatasetWriter(ds, resume=True) as w:
        w.add(random_episode(3, t=6, seed=2))
    n = len(td)
    _ = td[n - 1]
    t.add("commit between TransitionDataset() and first access", "handled", f"{n} transitions")
except Exception as exc:  # noqa: BLE001
    t.add("commit between TransitionDataset() and first access", "traceback", repr(exc)[:200])
# readers under a live writer
ds = W / "LIVE"
with DatasetWriter(ds, source={"kind": "test"}) as w:
    w.add(random_episode(0, t=3, seed=2))
stop = threading.Event()


def write():
    with DatasetWriter(ds, resume=True) as w:
        for e in range(1, 120):
            w.add(random_episode(e, t=3, seed=2))
            w.commit()


th = threading.Thread(target=write)
th.start()
errs, opens = [], 0
while th.is_alive():
    try:
        d = open_dataset(ds)
        for e in d.episode_ids[-3:]:
            d.episode(int(e))
        opens += 1
    except Exception as exc:  # noqa: BLE001
        errs.append(repr(exc)[:150])
th.join()
t.add(
    "open_dataset under a live writer",
    "handled" if not errs else "traceback",
    f"{opens} opens, {len(errs)} errors {errs[:2]}",
)
t.save()
