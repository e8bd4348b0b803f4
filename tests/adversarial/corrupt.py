"""Class 3 (corruption): byte flips of shards (checksummed and old), MCAP files, manifests
and release files; structural manifest edits. Read through open_dataset (every episode),
validate, info and the CLI; never a traceback, never silently wrong data."""

from __future__ import annotations

import json
import random
import shutil
import warnings
from pathlib import Path

import numpy as np
from common import TESTS, Table, cli, one_line_error, workdir

from dlo_data import open_dataset
from dlo_data.errors import DloDataError
from dlo_data.info import dataset_info
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.verify import verify_release
from dlo_data.store.reader import UncheckedShardsWarning
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

W = workdir("corrupt")
rnd = random.Random(33)
CLEAN = W / "clean"
with DatasetWriter(CLEAN, source={"kind": "test"}, row_group_bytes=2 * 7 * 900) as w:
    for e in range(8):
        w.add(random_episode(e, t=6, seed=3))
    w.commit()
    for e in range(8, 10):
        w.add(random_episode(e, t=6, seed=3))
OLD = TESTS / "data" / "old_newton_short"  # as written before read checksums


def read_all(root):
    """Every episode's arrays, through the default open (warnings recorded)."""
    with warnings.catch_warnings(record=True) as ws:
        warnings.simplefilter("always")
        ds = open_dataset(root)
        out = {}
        for e in ds.episode_ids:
            ep = ds.episode(int(e))
            out[int(e)] = [
                np.array(a) for a in (ep.states, ep.active, ep.index, ep.delta, ep.timestamps)
            ]
    warned = any(issubclass(x.category, UncheckedShardsWarning) for x in ws)
    return out, warned


def same(a, b):
    return a.keys() == b.keys() and all(
        all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a[k], b[k])) for k in a
    )


REF = {CLEAN: read_all(CLEAN)[0], OLD: read_all(OLD)[0]}
t = Table("corruption")


def _flipped_copy(src: Path, root: Path, rel: str, size: int) -> int:
    """`src` copied to `root` with one random bit of `rel` flipped; returns the byte offset."""
    shutil.copytree(src, root)
    p = root / rel
    b = bytearray(p.read_bytes())
    pos = rnd.randrange(size)
    b[pos] ^= 1 << rnd.randrange(8)
    p.write_bytes(bytes(b))
    return pos


def flip_case(name, src, rel, n, *, must_validate=False):
    p0 = src / rel
    size = p0.stat().st_size
    for i in range(n):
        root = W / f"{name}-{i}"
        pos = _flipped_copy(src, root, rel, size)
        case = f"{name} flip @{pos}"
        try:
            got, warned = read_all(root)
            if not same(got, REF[src]):
                if warned:
                    # old shards: read as the warning says; validate must still catch it
                    r = validate_dataset(root)
                    t.add(
                        case,
                        "handled" if not r.ok else "silent_wrong",
                        "warned; validate " + ("catches" if not r.ok else "MISSES"),
                    )
                else:
                    t.add(case, "silent_wrong", "different data, no error, no warning")
            else:
                if must_validate and validate_dataset(root).ok:
                    t.add(case, "silent_wrong", "validate passes a flipped file")
                else:
                    t.add(case, "handled", "read good data")
        except DloDataError as exc:
            t.add(case, "handled", str(exc)[:80])
        except RecursionError as exc:
            t.add(case, "traceback", repr(exc)[:200])
        except Exception as exc:  # noqa: BLE001
            t.add(case, "traceback", f"{type(exc).__name__}: {exc}"[:200])
        shutil.rmtree(root)


flip_case("parquet", CLEAN, "data/shard-00000.parquet", 100, must_validate=True)
flip_case("oldparquet", OLD, "data/shard-00010.parquet", 30, must_validate=True)


def validate_flip(name, src, rel, n):
    size = (src / rel).stat().st_size
    for i in range(n):
        root = W / f"{name}-{i}"
        pos = _flipped_copy(src, root, rel, size)
        try:
            r = validate_dataset(root)
            t.add(
                f"{name} flip @{pos}",
                "handled" if not r.ok else "silent_wrong",
                str(r.errors[0])[:80] if r.errors else "validate passes",
            )
        except Exception as exc:  # noqa: BLE001
            t.add(f"{name} flip @{pos}", "traceback", f"{type(exc).__name__}: {exc}"[:200])
        shutil.rmtree(root)


validate_flip("mcap", CLEAN, "mcap/shard-00000.mcap", 30)


def manifest_case(case, root, ref):
    """open/read, info, validate on a damaged manifest: an error or the right data."""
    for what in ("open", "info", "validate"):
        try:
            if what == "open":
                got, _ = read_all(root)
                if not same(got, ref):
                    return t.add(f"{case} [{what}]", "silent_wrong", "opened with other data")
            elif what == "info":
                dataset_info(root)
            else:
                r = validate_dataset(root)
                if r.ok and what == "validate":
                    # a flip validate accepts must leave the data as it was
                    got, _ = read_all(root)
                    if not same(got, ref):
                        return t.add(f"{case} [{what}]", "silent_wrong", "validate passes")
        except DloDataError:
            continue
        except Exception as exc:  # noqa: BLE001
            return t.add(f"{case} [{what}]", "traceback", f"{type(exc).__name__}: {exc}"[:200])
    t.add(case, "handled")


text = (CLEAN / "manifest.json").read_bytes()
for i in range(80):
    root = W / f"man-{i}"
    shutil.copytree(CLEAN, root)
    b = bytearray(text)
    pos = rnd.randrange(len(b))
    b[pos] ^= 1 << rnd.randrange(8)
    (root / "manifest.json").write_bytes(bytes(b))
    manifest_case(f"manifest flip @{pos}", root, REF[CLEAN])
    shutil.rmtree(root)


def edit(name, fn, expect_error=True):
    root = W / f"edit-{name}"
    shutil.copytree(CLEAN, root)
    d = json.loads((root / "manifest.json").read_text())
    d = fn(d) or d
    (root / "manifest.json").write_text(json.dumps(d) if not isinstance(d, str) else d)
    try:
        r = validate_dataset(root)
        if expect_error and r.ok:
            t.add(f"edit {name}", "silent_wrong", "validate passes")
            return
    except Exception as exc:  # noqa: BLE001
        t.add(f"edit {name}", "traceback", f"{type(exc).__name__}: {exc}"[:200])
        return
    manifest_case(f"edit {name}", root, REF[CLEAN])
    try:  # a resumed writer: refuses in one line or goes on, and what it writes validates
        with DatasetWriter(root, resume=True) as w:
            w.add(random_episode(50, t=6, seed=3))
        r = validate_dataset(root)
        if not r.ok and expect_error is False:
            t.add(f"edit {name} [resumed writer]", "silent_wrong", str(r.errors[0])[:150])
        elif r.ok and len(read_all(root)[0]) != len(REF[CLEAN]) + 1:
            t.add(f"edit {name} [resumed writer]", "lost", "episodes lost by the resume")
        else:
            t.add(f"edit {name} [resumed writer]", "handled", "resumed")
    except DloDataError as exc:
        t.add(f"edit {name} [resumed writer]", "handled", str(exc)[:100])
    except Exception as exc:  # noqa: BLE001
        t.add(f"edit {name} [resumed writer]", "traceback", f"{type(exc).__name__}: {exc}"[:200])
    for cmd in (["info", root], ["validate", root, "-j", "1"], ["stats", root]):
        rc, so, se, hung = cli(cmd)
        if hung or "Traceback" in se or (rc not in (0, 1) and not one_line_error(rc, se)):
            t.add(f"edit {name} [{cmd[0]} cli]", "traceback" if not hung else "hang", se[-300:])
    shutil.rmtree(root)


def drop_episode(d):
    i = 3
    for k in d["episodes"]:
        del d["episodes"][k][i]
    d["totals"]["episodes"] -= 1


def deep(n):
    return "[" * n + "]" * n


edit("drop episode", drop_episode)
edit("stats empty", lambda d: d.update(stats={}))
edit("stats malformed", lambda d: d.update(stats={"state": {"count": "x"}}))
edit("stats list", lambda d: d.update(stats=[1, 2]))
edit("deep manifest", lambda d: '{"format": "dlo-data", "x": ' + deep(100000) + "}")
edit("deep episode_meta", lambda d: d.update(episode_meta={"0": json.loads(deep(200))}))
edit("rows lowered", lambda d: d["episodes"]["rows"].__setitem__(0, 5))
edit("source swapped", lambda d: d["episodes"]["source"].__setitem__(0, "real"))
edit("shard totals", lambda d: d["shards"][0].__setitem__("transitions", 1))
edit("totals", lambda d: d["totals"].__setitem__("rows", 7))
edit("no footer crc", lambda d: [s.pop("footer_crc32") for s in d["shards"]], expect_error=False)
edit("shard removed", lambda d: d["shards"].pop())
edit("null", lambda d: "null")
edit("episodes string", lambda d: d.update(episodes="abc"))
edit("rules string", lambda d: d.update(rules="abc"))
edit("schema 9.0", lambda d: d.update(schema_version="9.0"))
root = W / "edit-bin"
shutil.copytree(CLEAN, root)
(root / "manifest.json").write_bytes(b"\xff\xfe" + text[2:])
manifest_case("manifest not utf-8", root, REF[CLEAN])

# footer flips with no footer_crc32 in the manifest
root = W / "foot"
shutil.copytree(CLEAN, root)
d = json.loads((root / "manifest.json").read_text())
for s in d["shards"]:
    s.pop("footer_crc32", None)
(root / "manifest.json").write_text(json.dumps(d))
FOOT = root
data = (root / "data/shard-00000.parquet").read_bytes()
flen = int.from_bytes(data[-8:-4], "little")
for k in range(0, flen, max(1, flen // 40)):
    r2 = W / f"foot-{k}"
    shutil.copytree(FOOT, r2)
    b = bytearray(data)
    b[len(b) - 8 - flen + k] ^= 0x55
    (r2 / "data/shard-00000.parquet").write_bytes(bytes(b))
    manifest_case(f"footer flip (no crc) +{k}", r2, REF[CLEAN])
    shutil.rmtree(r2)

# release files
REL = W / "REL"
build_release([CLEAN], REL, ReleaseOptions(name="c", version="1", figures=False, jobs=1))
for name in ("README.md", "meta/stats.json", "checksums.sha256"):
    r2 = W / "REL2"
    shutil.copytree(REL, r2)
    p = r2 / name
    p.write_bytes(b"\xff\xfe\x00bad" + p.read_bytes())
    rc, so, se, hung = cli(["verify", r2])
    ok = rc == 1 and "Traceback" not in se
    t.add(f"release {name} not utf-8 [verify]", "handled" if ok else "traceback", (so + se)[-200:])
    shutil.rmtree(r2)
shards = sorted((REL / "data").rglob("*.parquet"))
for i in range(10):
    r2 = W / "REL3"
    shutil.copytree(REL, r2)
    p = r2 / shards[i % len(shards)].relative_to(REL)
    b = bytearray(p.read_bytes())
    pos = rnd.randrange(len(b))
    b[pos] ^= 0x10
    p.write_bytes(bytes(b))
    rep = verify_release(r2)
    t.add(f"release shard flip @{pos}", "handled" if not rep.ok else "silent_wrong")
    shutil.rmtree(r2)
t.save()
