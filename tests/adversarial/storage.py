"""Class 1 (storage faults) and class 2 part (SIGKILL at the N-th call): Python-level faults
in release/export --overwrite, in-place upgrade and a resumable ingest; real full disks on
small tmpfs mounts."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
from _ingest_helpers import write_chain
from _release_helpers import write_sim_input
from common import Table, cli, counts, faulted, leftovers, one_line_error, workdir

from dlo_data import open_dataset
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.verify import verify_release
from dlo_data.store.manifest import load_manifest
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

warnings.simplefilter("ignore")

KIND = sys.argv[1] if len(sys.argv) > 1 else "faults"  # faults | kill | disk
W = workdir(KIND)
SIM = write_sim_input(W / "sim", 6, 3)
REL0 = W / "ref" / "REL"
build_release([SIM], REL0, ReleaseOptions(name="adv", version="0.1.0", figures=False, jobs=1))
OLD = W / "ref" / "OLDDS"
with DatasetWriter(OLD, source={"kind": "test"}, checksums=False, mcap_encoding="json") as w:
    for e in range(4):
        w.add(random_episode(e, t=3, seed=7))
        if e == 1:
            w.commit()
RIG = W / "rig"
rng = np.random.default_rng(21)
for k in range(6):
    write_chain(RIG / f"collect_{k:03d}", rng, 2)
EXP0 = W / "ref" / "EXP"
assert cli(["export", SIM, "--out", EXP0])[0] == 0


def tree(p: Path) -> dict:
    return {
        q.relative_to(p).as_posix(): hashlib.sha256(q.read_bytes()).hexdigest()
        for q in sorted(p.rglob("*"))
        if q.is_file()
    }


EXP_OLD = tree(EXP0)


def overwrite_release_args(out: Path) -> list:
    """`release SIM --out OUT --overwrite` as every overwrite case runs it."""
    return ["release", SIM, "--out", out, "--overwrite", "--no-figures", "-j", "1", "--name",
            "adv", "--version", "0.2.0"]


def case_release(base: Path):
    shutil.copytree(REL0, base / "REL")
    return overwrite_release_args(base / "REL")


def check_release(base: Path, rc):
    rel = base / "REL"
    if not rel.exists():
        return "lost", "no release"
    r = verify_release(rel)
    if not r.ok:
        return "lost", f"release fails verify: {r.errors[0] if r.errors else ''}"
    v = load_manifest(rel).source["version"]
    if rc == 0 and v != "0.2.0":
        return "silent_wrong", "exit 0 but old release"
    return "handled", v


def case_export(base: Path):
    shutil.copytree(EXP0, base / "EXP")
    return ["export", SIM, "--out", base / "EXP", "--overwrite"]


def check_export(base: Path, rc):
    e = base / "EXP"
    if not e.exists():
        return "lost", "no export"
    t = tree(e)
    if set(t) != set(EXP_OLD):
        return "lost", f"export tree differs: {sorted(set(t) ^ set(EXP_OLD))[:3]}"
    return "handled", ""


def case_upgrade(base: Path):
    shutil.copytree(OLD, base / "DS")
    return ["upgrade", base / "DS", "-j", "1"]


def check_upgrade(base: Path, rc):
    ds = base / "DS"
    if not ds.exists():
        return "lost", "no dataset"
    r = validate_dataset(ds)
    if not r.ok:
        return "lost", str(r.errors[0])
    a, b = open_dataset(OLD), open_dataset(ds)
    if list(a.episode_ids) != list(b.episode_ids) or any(
        not np.array_equal(a.episode(int(e)).states, b.episode(int(e)).states)
        for e in a.episode_ids
    ):
        return "silent_wrong", "episodes differ"
    new = b.manifest.shards[0].footer_crc32 is not None
    if rc == 0 and not new:
        return "silent_wrong", "exit 0, not upgraded"
    return "handled", "new" if new else "old"


def case_ingest(base: Path):
    return [
        "ingest",
        RIG,
        "--format",
        "tuples",
        "--out",
        base / "DS",
        "--no-progress",
        "--commit-every",
        "0",
    ]


def check_ingest(base: Path, rc):
    ds = base / "DS"
    committed = []
    if (ds / "manifest.json").exists():
        r = validate_dataset(ds)
        if not r.ok:
            return "lost", "committed part fails validate: " + str(r.errors[0])
        committed = list(load_manifest(ds).episodes.id)
    if rc == 0 and len(committed) != 6:
        return "silent_wrong", f"exit 0 with {len(committed)} of 6"
    if rc != 0:  # resume finishes the rest
        args = case_ingest(base) + (["--resume"] if (ds / "manifest.json").exists() else [])
        rc2, so, se, hung = cli(args)
        if rc2 != 0:
            return "lost", f"resume failed: {se[-300:]}"
        m = load_manifest(ds)
        if sorted(m.episodes.id) != list(range(6)) or not validate_dataset(ds).ok:
            return "lost", f"after resume {sorted(m.episodes.id)}"
        if list(m.episodes.id)[: len(committed)] != committed:
            return "lost", "committed episodes changed"
    return "handled", f"{len(committed)} committed"


CASES = {
    "release": (case_release, check_release),
    "export": (case_export, check_export),
    "upgrade": (case_upgrade, check_upgrade),
    "ingest": (case_ingest, check_ingest),
}


def positions(n, k):
    if n <= 0:
        return []
    return sorted({max(1, min(n, round(1 + i * (n - 1) / max(1, k - 1)))) for i in range(k)})


def fault_runs(table, codes, per_fn):
    for name, (make, check) in CASES.items():
        probe = W / f"probe-{name}"
        probe.mkdir()
        c = counts(make(probe))
        print(name, c, flush=True)
        for fn, n in c.items():
            for at in positions(n, per_fn):
                for code in codes:
                    base = W / f"{name}-{fn}-{at}-{code}"
                    base.mkdir()
                    args = make(base)
                    rc, so, se, hung = faulted(fn, at, code, args)
                    case = f"{name} {fn}#{at} {code}"
                    if hung:
                        table.add(case, "hang")
                        continue
                    if code != "KILL" and "Traceback" in se:
                        table.add(case, "traceback", se[-400:])
                        continue
                    if code != "KILL" and rc not in (0,) and not one_line_error(rc, se):
                        table.add(case, "traceback", f"rc {rc}: {se[-300:]}")
                        continue
                    if code == "KILL" and rc not in (-9, 0):
                        table.add(case, "traceback", f"rc {rc}: {se[-300:]}")
                        continue
                    outcome, note = check(base, rc)
                    if outcome == "handled" and name != "ingest":  # a clean re-run: nothing left
                        rc2, _, se2, _ = cli(args)
                        left = leftovers(base)
                        if rc2 != 0:
                            outcome, note = "lost", f"clean re-run failed: {se2[-300:]}"
                        elif left:
                            outcome, note = "lost", f"left after a clean re-run: {left}"
                    table.add(case, outcome, note)
                    shutil.rmtree(base, ignore_errors=True)


def disk_runs(table):
    """Real ENOSPC: tmpfs mounts of a few sizes; outputs there, inputs on the normal disk."""
    for size in ("64k", "96k", "128k", "192k", "256k", "1200k"):
        mnt = W / f"tmpfs-{size}"
        mnt.mkdir()
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], check=True
        )
        try:
            for name, args in (
                ("release", ["release", SIM, "--out", mnt / "REL", "--no-figures", "-j", "1"]),
                ("export", ["export", SIM, "--out", mnt / "EXP"]),
                ("upgrade", ["upgrade", OLD, "--out", mnt / "UP", "-j", "1"]),
                (
                    "ingest",
                    [
                        "ingest",
                        RIG,
                        "--format",
                        "tuples",
                        "--out",
                        mnt / "DS",
                        "--no-progress",
                        "--commit-every",
                        "0",
                    ],
                ),
            ):
                rc, so, se, hung = cli(args)
                case = f"tmpfs {size} {name}"
                if hung:
                    table.add(case, "hang")
                    continue
                if "Traceback" in se or (rc != 0 and not one_line_error(rc, se)):
                    table.add(case, "traceback", se[-400:])
                    continue
                out = Path(args[3] if name != "ingest" else args[5])
                left = [
                    p.name
                    for p in mnt.iterdir()
                    if p.name.startswith((".tmp-", ".old-")) or p.name.endswith(".lock")
                ]
                if left:
                    table.add(case, "lost", f"left on the full disk: {left}")
                    continue
                if rc == 0:
                    ok = (
                        verify_release(out).ok
                        if name == "release"
                        else validate_dataset(out).ok
                        if name in ("upgrade", "ingest")
                        else True
                    )
                    table.add(case, "handled" if ok else "silent_wrong", "fit")
                elif name == "ingest" and (out / "manifest.json").exists():
                    r = validate_dataset(out)
                    table.add(
                        case,
                        "handled" if r.ok else "lost",
                        f"{len(load_manifest(out).episodes.id)} committed; " + se.strip()[:120],
                    )
                else:
                    table.add(case, "handled" if not out.exists() else "lost", se.strip()[:160])
                for p in mnt.iterdir():
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
            # overwrite a release that fits with one that cannot fit beside it
            shutil.copytree(REL0, mnt / "REL") if size == "1200k" else None
            if size == "1200k":
                filler = mnt / "filler"
                free = shutil.disk_usage(mnt).free
                filler.write_bytes(b"\0" * max(0, free - 60_000))
                rc, so, se, hung = cli(
                    overwrite_release_args(mnt / "REL")
                )
                case = "tmpfs full: release --overwrite"
                if hung or "Traceback" in se:
                    table.add(case, "traceback" if not hung else "hang", se[-300:])
                else:
                    outcome, note = check_release(mnt, rc)
                    table.add(case, outcome, note + " " + se.strip()[:160])
        finally:
            subprocess.run(["umount", str(mnt)])


t = Table({"faults": "storage", "kill": "sigkill", "disk": "fulldisk"}[KIND])
if KIND == "faults":
    fault_runs(t, ["EIO", "ENOSPC"], 2)
elif KIND == "kill":
    fault_runs(t, ["KILL"], 3)
else:
    disk_runs(t)
t.save()
