"""Class 6 (hostile ingest inputs): one hostile file among good tuples, hostile HDF5
recordings, hostile frames.jsonl rows. Run through the CLI under a 3 GB address-space limit
and a 60 s timeout: the hostile file must be named (rejected or refused), never accepted."""

from __future__ import annotations

import os
import resource
import subprocess
import time
import zipfile

import h5py
import numpy as np
from _ingest_helpers import nudge, rope_state, write_chain, write_tuple
from common import ENV, PY, Table, workdir

W = workdir("ingest")
t = Table("ingest")


def limit():
    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))


def ingest(src, fmt, out, timeout=60):
    t0 = time.monotonic()
    try:
        p = subprocess.run(
            [
                PY,
                "-m",
                "dlo_data.cli",
                "ingest",
                str(src),
                "--format",
                fmt,
                "--out",
                str(out),
                "--no-progress",
            ],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=ENV,
            preexec_fn=limit,
            start_new_session=True,
        )
        return p.returncode, p.stdout, p.stderr, time.monotonic() - t0
    except subprocess.TimeoutExpired:
        return None, "", "", timeout


def judge(case, res, named, good_transitions=None, out=None):
    rc, so, se, dt = res
    if rc is None:
        return t.add(case, "hang", "over 60 s")
    if "Traceback" in se or "MemoryError" in se:
        return t.add(case, "traceback", se[-300:])
    if rc < 0 or rc == 137:
        return t.add(case, "lost", f"killed rc {rc} (memory?)")
    if rc == 0:
        if named in so or named in se:
            return t.add(case, "handled", f"rejected, named ({dt:.1f} s)")
        return t.add(case, "silent_wrong", "accepted without naming it: " + so[-200:])
    if rc == 2 and (named in se or named in so):  # each skip named, then one closing line
        return t.add(case, "handled", f"refused: {se.strip()[-120:]} ({dt:.1f} s)")
    return t.add(case, "traceback", f"rc {rc}: {se[-200:]}")


def rig_with(name, mutate):
    src = W / name / "collect_0"
    made = write_chain(src, np.random.default_rng(3), 5)
    mutate(src / "tuple_002.npz", made[2])
    return src


def fields(**over):
    def m(p, tup):
        write_tuple(
            p,
            tup["s_obs"],
            tup["s_next"],
            link_a=12,
            tgt_a=np.r_[tup["s_obs"][12, :2] + 0.01, 0.05],
        )
        with np.load(p) as z:
            arrays = {**dict(z), **over}
        np.savez(p, **arrays)

    return m


def replace_with(fn):
    def m(p, tup):
        p.unlink()
        fn(p)

    return m


def big_header(p):
    # an .npy member whose header declares (10^6, 10^6) float64, no data
    hdr = "{'descr': '<f8', 'fortran_order': False, 'shape': (1000000, 1000000), }"
    hdr = hdr + " " * (63 - (len(hdr) + 10) % 64) + "\n"
    npy = b"\x93NUMPY\x01\x00" + len(hdr).to_bytes(2, "little") + hdr.encode()
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("s_obs.npy", npy)
        z.writestr("s_next.npy", npy)


def zip_bomb(p):
    with zipfile.ZipFile(p, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("s_obs.npy", b"\0" * (300 << 20))


cases = {
    "execA 'false'": fields(execA=np.str_("false")),
    "execA 2": fields(execA=np.int64(2)),
    "linkA 3.7": fields(linkA=np.float64(3.7)),
    "linkA 1e30": fields(linkA=np.float64(1e30)),
    "linkA -5": fields(linkA=np.int64(-5)),
    "linkA 70": fields(linkA=np.int64(70)),
    "rc '0'": fields(rc=np.str_("0")),
    "complex s_next": None,
    "nan state": None,
    "inf state": None,
    "shape (69,3)": None,
    "shape (1,70,3)": None,
    "string state": fields(s_obs=np.str_("abc")),
    "object state (pickle)": fields(s_obs=np.array([object()], dtype=object)),
    "float16 state": None,
    "tgtA shape (2,)": fields(tgtA=np.array([0.1, 0.1])),
    "tgtA complex": fields(tgtA=np.array([0.1, 0.1, 0.05]) + 0j),
    "tgtA 1e9": fields(tgtA=np.array([1e9, 0.1, 0.05])),
    "mode garbage": fields(mode=np.str_("zzz")),
    "/dev/zero symlink": replace_with(lambda p: os.symlink("/dev/zero", p)),
    "/dev/urandom symlink": replace_with(lambda p: os.symlink("/dev/urandom", p)),
    "fifo": replace_with(lambda p: os.mkfifo(p)),
    "directory": replace_with(lambda p: p.mkdir()),
    "empty file": replace_with(lambda p: p.write_bytes(b"")),
    "random bytes": replace_with(lambda p: p.write_bytes(os.urandom(5000))),
    "truncated npz": None,
    "sparse 4 GB file": replace_with(lambda p: os.truncate(open(p, "wb").name, 4 << 30)),
    "npz header (1e6,1e6)": replace_with(big_header),
    "zip member 300 MB of zeros": replace_with(zip_bomb),
    "symlink loop": replace_with(lambda p: os.symlink(p.name, p)),
    "dangling symlink": replace_with(lambda p: os.symlink("/nonexistent/x.npz", p)),
}


def state_mut(kind):
    def m(p, tup):
        s = np.array(tup["s_next"])
        if kind == "complex s_next":
            s = s + 1e-3j
        elif kind == "nan state":
            s[5, 0] = np.nan
        elif kind == "inf state":
            s[5, 0] = np.inf
        elif kind == "shape (69,3)":
            s = s[:69]
        elif kind == "shape (1,70,3)":
            s = s[None]
        elif kind == "float16 state":
            s = s.astype(np.float16)
        write_tuple(p, tup["s_obs"], s)

    return m


def truncated(p, tup):
    b = p.read_bytes()
    p.write_bytes(b[: len(b) // 2])


for name, m in cases.items():
    if m is None:
        m = truncated if name == "truncated npz" else state_mut(name)
    src = rig_with(name.replace("/", "_").replace(" ", "_"), m)
    judge(f"tuples: {name}", ingest(src.parent, "tuples", W / f"out-{len(t.rows)}"), "tuple_002")


# ALOHA HDF5
def aloha(path, **override):
    rng = np.random.default_rng(6)
    s = [rope_state(rng)]
    for _ in range(3):
        s.append(nudge(s[-1], rng))
    g = {
        "active": np.array([[True, False]] * 3),
        "index": np.array([[3, 0]] * 3),
        "delta": np.tile([[0.01, 0.0], [0.0, 0.0]], (3, 1, 1)),
    }
    state = override.pop("rope_state", np.stack(s))
    g.update(override)
    with h5py.File(path, "w") as f:
        if isinstance(state, tuple):
            f.create_dataset("rope_state", shape=state, dtype="f4", chunks=(1, 70, 3))
        else:
            f.create_dataset("rope_state", data=state)
        gg = f.create_group("rope_action")
        for k, v in g.items():
            gg.create_dataset(k, data=v)


h5cases = {
    "index 3.7": {"index": np.array([[3.0, 0], [3.7, 0], [3.0, 0]])},
    "active 0.5": {"active": np.array([[1.0, 0], [0.5, 0], [1.0, 0]])},
    "delta complex": {"delta": np.tile([[0.01, 0.0], [0.0, 0.0]], (3, 1, 1)) + 0j},
    "state complex": {"rope_state": np.zeros((4, 70, 3), np.complex128)},
    "state (10^6,70,3) chunked empty": {"rope_state": (10**6, 70, 3)},
    "state (10^9,70,3) chunked empty": {"rope_state": (10**9, 70, 3)},
    "state (4,71,3)": {"rope_state": np.zeros((4, 71, 3), np.float32)},
    "state int8": {"rope_state": np.zeros((4, 70, 3), np.int8)},
    "index 1e12": {"index": np.array([[1e12, 0]] * 3)},
    "active strings": {"active": np.array([[b"true", b"false"]] * 3)},
}
for name, over in h5cases.items():
    p = W / f"h5-{len(t.rows)}" / "episode_0.hdf5"
    p.parent.mkdir()
    aloha(p, **over)
    judge(
        f"aloha: {name}", ingest(p.parent, "aloha-hdf5", W / f"out-{len(t.rows)}"), "episode_0.hdf5"
    )
for name, fn in (
    ("fifo", lambda p: os.mkfifo(p)),
    ("/dev/zero", lambda p: os.symlink("/dev/zero", p)),
    ("random bytes", lambda p: p.write_bytes(os.urandom(4096))),
    ("empty", lambda p: p.write_bytes(b"")),
):
    d = W / f"h5x-{len(t.rows)}"
    d.mkdir()
    fn(d / "episode_0.hdf5")
    judge(f"aloha: {name}", ingest(d, "aloha-hdf5", W / f"out-{len(t.rows)}"), "episode_0.hdf5")
# frames.jsonl rows, in process (the parser every rgbd recording goes through)
from dlo_data.ingest import IngestError  # noqa: E402
from dlo_data.ingest.rgbd import _rig_rows  # noqa: E402

s = rope_state(np.random.default_rng(5))
row = {
    "tgtA": [float(s[10, 0]) + 0.01, float(s[10, 1]), 0.05],
    "linkA": 10,
    "tgtB": None,
    "linkB": -1,
}
for field, value in (
    ("execA", "false"),
    ("execA", "no"),
    ("execA", 2),
    ("linkA", 10.7),
    ("linkA", "10"),
    ("linkA", True),
    ("linkA", [10]),
    ("tgtA", "abc"),
    ("tgtA", [1, 2]),
    ("tgtA", [float("nan"), 0, 0]),
):
    case = f"frames.jsonl: {field}={value!r}"
    try:
        _keep, steps, _ = _rig_rows([row, {**row, field: value}, row], "frames.jsonl")
        if steps[1].problem is None:
            t.add(case, "silent_wrong", "accepted")
        else:  # flagged: the step is dropped and the episode split there, reported
            t.add(case, "handled", f"flagged {steps[1].problem[0]}")
    except IngestError as exc:
        t.add(case, "handled", str(exc)[:100])
    except Exception as exc:  # noqa: BLE001
        t.add(case, "traceback", f"{type(exc).__name__}: {exc}"[:200])
t.save()
