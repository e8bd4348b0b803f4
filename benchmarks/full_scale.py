"""Full-scale rehearsal: every command on a forwarddlo-sized dataset, timed, with peak RSS.

Makes a schema-valid SYNTHETIC dataset (random planar chains, not physics; the manifest's
source says so) of the paper's size, 43,200 episodes x 56 transitions = 2,419,200 transitions,
then times each step in its own subprocess and reads that process tree's peak RSS (ru_maxrss
from os.wait4: the largest single process of the tree, children included):

  write (Parquet + MCAP, the real DatasetWriter), validate, info, stats, release, verify,
  datasets.load_dataset of the release, the loaders' column cache, one epoch of
  TransitionDataset and of WindowDataset(10) through a torch DataLoader, phi features at batch
  4096, serve + remote open, export --format lerobot.

Each step has a plain anchor measured in the same run where one exists (pyarrow reads and
writes of the same files, a file copy, a sha256 pass, a plain HTTP download, an in-memory
gather). A failing step is reported as failed with its one-line reason and the run goes on.
With `--episodes N` below full size, size-linear steps also get a full-size estimate
(seconds x 43,200 / N), labelled "est."; goals are judged on that estimate.

    python benchmarks/full_scale.py                          # full size (~2.4 M transitions)
    python benchmarks/full_scale.py --episodes 2000 --markdown /tmp/fs.md --keep
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FULL_EPISODES = 43_200
T = 56
N_SEG = 70
CHUNK = 500  # episodes generated per batch (bounded memory while writing)
BATCH = 4096
GIB = 1 << 30
REPO = Path(__file__).resolve().parents[1]


# -- synthetic data (vectorised; same distribution as dlo_data.synthetic.random_episode) ------
def synthetic_chunk(first_id: int, count: int, seed: int = 0) -> list[Any]:
    """`count` random schema-valid episodes (NOT physics): planar chains, 0.01 m spacing."""
    from dlo_data.records import EpisodeRecord

    rng = np.random.default_rng([seed, first_id])
    m = count * (T + 1)
    turn = np.cumsum(rng.normal(0.0, 0.15, size=(m, N_SEG - 1)), axis=1)
    turn += rng.uniform(0, 2 * np.pi, size=(m, 1))
    steps = np.stack([np.cos(turn), np.sin(turn)], axis=-1) * 0.01
    xy = np.concatenate([np.zeros((m, 1, 2)), np.cumsum(steps, axis=1)], axis=1)
    xy += rng.uniform(-0.1, 0.1, size=(m, 1, 2)) - xy.mean(axis=1, keepdims=True)
    states = np.concatenate([xy, np.full((m, N_SEG, 1), 0.005)], axis=2).astype(np.float32)
    states = states.reshape(count, T + 1, N_SEG, 3)
    mode = rng.choice(3, size=(count, T), p=[0.4, 0.4, 0.2])
    active = np.stack([mode != 1, mode != 0], axis=-1)
    index = rng.integers(0, N_SEG, size=(count, T, 2))
    for _ in range(100):  # bimanual grasps keep >= 10 segments apart
        bad = (mode == 2) & (np.abs(index[..., 0] - index[..., 1]) < 10)
        if not bad.any():
            break
        index[bad] = rng.integers(0, N_SEG, size=(int(bad.sum()), 2))
    ang = rng.uniform(0, 2 * np.pi, size=(count, T, 2))
    mag = rng.uniform(0.005, 0.030, size=(count, T, 2))
    delta = (np.stack([np.cos(ang), np.sin(ang)], axis=-1) * mag[..., None]).astype(np.float32)
    settle = rng.uniform(0.2, 1.0, size=(count, T)).astype(np.float32)
    ts = np.arange(T + 1, dtype=np.float64) * 2.0
    return [
        EpisodeRecord.from_actions(
            first_id + i, states[i], active[i], index[i], delta[i], source="sim",
            rope_id="synthetic", recipe_id="synthetic", timestamps=ts,
            diagnostics={"settle_time": settle[i], "settle_timed_out": np.zeros(T, dtype=bool)})
        for i in range(count)
    ]


SOURCE = {"kind": "synthetic", "note": "benchmarks/full_scale.py: random chains, NOT physics"}


# -- step bodies (run in a worker subprocess: `--worker NAME`) ---------------------------------
def _files(root: Path, pattern: str) -> list[Path]:
    return sorted(root.rglob(pattern))


def shard_bytes(a: argparse.Namespace) -> int | None:
    """With --shard-scale, the target shard size scaled with the episode count, so a reduced
    run cuts as many shards as the full-size one (what parallel steps spread over)."""
    if not a.shard_scale:
        return None
    from dlo_data.store.shard_sink import DEFAULT_SHARD_BYTES

    return max(1 << 20, int(DEFAULT_SHARD_BYTES * min(1.0, a.episodes / FULL_EPISODES)))


def w_write(a: argparse.Namespace) -> dict[str, Any]:
    from dlo_data import DatasetWriter

    spent, cpu, n_tr = 0.0, 0.0, 0
    size = shard_bytes(a)
    kw = {"target_shard_bytes": size} if size else {}
    with DatasetWriter(a.ds, source=SOURCE, overwrite=True, mcap_encoding=a.mcap_encoding,
                       **kw) as w:
        for first in range(0, a.episodes, CHUNK):
            recs = synthetic_chunk(first, min(CHUNK, a.episodes - first))
            t0, c0 = time.perf_counter(), time.process_time()  # process: all its threads
            w.add_many(recs)
            spent += time.perf_counter() - t0
            cpu += time.process_time() - c0
            n_tr += sum(r.n_transitions for r in recs)
            del recs
        t0, c0 = time.perf_counter(), time.process_time()
    spent += time.perf_counter() - t0  # the final commit
    cpu += time.process_time() - c0
    mcap = sum(p.stat().st_size for p in _files(a.ds, "*.mcap"))
    parquet = sum(p.stat().st_size for p in _files(a.ds, "*.parquet"))
    return {"seconds": spent, "transitions": n_tr, "cpu_seconds": cpu,
            "note": f"generation excluded; {cpu:.1f} CPU-s, {n_tr / cpu:,.0f} tr per CPU-s; "
                    f"MCAP ({a.mcap_encoding}) {mcap / 1e9:.2f} GB = {mcap / parquet:.2f}x "
                    f"the Parquet {parquet / 1e9:.2f} GB"}


def w_anchor_write(a: argparse.Namespace) -> dict[str, Any]:
    """pyarrow.parquet.write_table (zstd) of the same Arrow tables, on up to 4,000 episodes."""
    import pyarrow.parquet as pq

    from dlo_data.schema import current_schema
    from dlo_data.store.arrow_table import records_to_table

    n = min(a.episodes, 4000)
    out = Path(tempfile.mkdtemp(dir=a.out))
    spent, cpu, n_tr = 0.0, 0.0, 0
    for first in range(0, n, CHUNK):
        recs = synthetic_chunk(first, min(CHUNK, n - first))
        table = records_to_table(recs, current_schema())
        t0, c0 = time.perf_counter(), time.process_time()
        pq.write_table(table, out / f"{first}.parquet", compression="zstd", compression_level=3)
        spent += time.perf_counter() - t0
        cpu += time.process_time() - c0
        n_tr += sum(r.n_transitions for r in recs)
    shutil.rmtree(out)
    return {"seconds": spent, "transitions": n_tr, "cpu_seconds": cpu,
            "label": f"pq.write_table ({n:,} ep.)"}


def _read_all(root: Path) -> int:
    import pyarrow.parquet as pq

    rows = 0
    for p in _files(root, "*.parquet"):
        rows += pq.read_table(p).num_rows
    return rows


def w_anchor_read(a: argparse.Namespace) -> dict[str, Any]:
    t0 = time.perf_counter()
    _read_all(Path(a.target))
    return {"seconds": time.perf_counter() - t0, "label": "pq.read_table"}


def w_anchor_hash_read(a: argparse.Namespace) -> dict[str, Any]:
    t0 = time.perf_counter()
    for p in _files(Path(a.target), "*"):
        if p.is_file():
            h = hashlib.sha256()
            with p.open("rb") as f:
                while chunk := f.read(1 << 22):
                    h.update(chunk)
    _read_all(Path(a.target))
    return {"seconds": time.perf_counter() - t0, "label": "sha256 + pq.read_table"}


def w_anchor_copy(a: argparse.Namespace) -> dict[str, Any]:
    dst = Path(tempfile.mkdtemp(dir=a.out)) / "copy"
    t0 = time.perf_counter()
    shutil.copytree(a.ds, dst)
    dt = time.perf_counter() - t0
    shutil.rmtree(dst.parent)
    return {"seconds": dt, "label": "copytree of the dataset"}


def w_anchor_rewrite(a: argparse.Namespace) -> dict[str, Any]:
    import pyarrow.parquet as pq

    dst = Path(tempfile.mkdtemp(dir=a.out))
    t0 = time.perf_counter()
    for i, p in enumerate(_files(Path(a.ds), "*.parquet")):
        pq.write_table(pq.read_table(p), dst / f"{i}.parquet", compression="zstd")
    dt = time.perf_counter() - t0
    shutil.rmtree(dst)
    return {"seconds": dt, "label": "pq read + write_table"}


def w_load_dataset(a: argparse.Namespace) -> dict[str, Any]:
    import datasets

    files = [str(p) for p in _files(a.release / "data", "*.parquet")]
    t0 = time.perf_counter()
    ds = datasets.load_dataset(str(a.release), split="train", cache_dir=str(a.out / "hf-cache"))
    n = len(ds)
    return {"seconds": time.perf_counter() - t0, "note": f"train split {n:,} rows, "
            f"{len(files)} files"}


def _loader(a: argparse.Namespace, kind: str) -> Any:
    from dlo_data.torch_data import TransitionDataset, WindowDataset

    if kind == "window":
        return WindowDataset(a.ds, 10)
    if kind == "phi":
        return TransitionDataset(a.ds, features=("phi",), normalizer=True)
    return TransitionDataset(a.ds)


def _mem_note() -> str:
    """Resident memory split: anonymous (heap) vs file-backed (the memory-mapped column cache,
    clean pages the kernel can drop under pressure; ru_maxrss counts both)."""
    try:
        status = Path("/proc/self/status").read_text().splitlines()
    except OSError:
        return ""
    kb = {ln.split(":")[0]: int(ln.split()[1]) for ln in status
          if ln.startswith(("RssAnon", "RssFile", "RssShmem"))}
    return (f"; resident at the end: anon {kb.get('RssAnon', 0) / 2**20:.2f} GiB, "
            f"file-backed {(kb.get('RssFile', 0) + kb.get('RssShmem', 0)) / 2**20:.2f} GiB")


def w_columns(a: argparse.Namespace) -> dict[str, Any]:
    t0 = time.perf_counter()
    ds = _loader(a, "transition")
    ds.columns()
    return {"seconds": time.perf_counter() - t0, "transitions": len(ds),
            "note": "first open: decode shards into the column cache" + _mem_note()}


def _epoch(a: argparse.Namespace, kind: str) -> dict[str, Any]:
    import torch

    from dlo_data.torch_data import make_loader

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    ds = _loader(a, kind)
    ds.columns()
    t_open = time.perf_counter() - t0
    loader = make_loader(ds, BATCH, seed=0, num_workers=0)
    key = "state" if kind != "window" else "states"
    t0, c0 = time.perf_counter(), time.process_time()
    items, check = 0, 0.0
    for batch in loader:
        items += batch[key].shape[0]
        check += float(batch[key][0, 0, 0].sum())
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"seconds": dt, "transitions": items * (10 if kind == "window" else 1),
            "items": items, "cpu_seconds": cpu,
            "note": f"{items:,} items, batch {BATCH}, 0 workers, 1 thread; open {t_open:.1f} s; "
                    f"{items / cpu:,.0f} items per CPU-s" + _mem_note()}


def w_epoch_transitions(a: argparse.Namespace) -> dict[str, Any]:
    return _epoch(a, "transition")


def w_epoch_windows(a: argparse.Namespace) -> dict[str, Any]:
    return _epoch(a, "window")


def w_epoch_phi(a: argparse.Namespace) -> dict[str, Any]:
    return _epoch(a, "phi")


def _gather_anchor(a: argparse.Namespace, k: int) -> dict[str, Any]:
    """Shuffled batches gathered with index_select from in-RAM tensors (no dataset layer)."""
    import torch

    from dlo_data.torch_data import TransitionDataset

    torch.set_num_threads(1)
    cols = TransitionDataset(a.ds).columns()
    states = cols.states.clone()  # in RAM
    action = cols.action.clone()
    r = states.shape[0]
    n = r - k
    wins = states.as_strided((n, k + 1, N_SEG, 3), (N_SEG * 3, N_SEG * 3, 3, 1))
    perm = torch.from_numpy(np.random.default_rng(0).permutation(n))
    t0 = time.perf_counter()
    for s in range(0, n, BATCH):
        idx = perm[s : s + BATCH]
        torch.index_select(wins, 0, idx)
        torch.index_select(action, 0, idx)
    return {"seconds": time.perf_counter() - t0, "label": f"index_select in RAM (k+1={k + 1})"}


def w_anchor_gather1(a: argparse.Namespace) -> dict[str, Any]:
    return _gather_anchor(a, 1)


def w_anchor_gather10(a: argparse.Namespace) -> dict[str, Any]:
    return _gather_anchor(a, 10)


def _phi_rate(fn: Callable[[], Any], seconds: float = 3.0) -> tuple[float, float]:
    for _ in range(3):
        fn()
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n * BATCH / (time.perf_counter() - t0), n * BATCH / (time.process_time() - c0)


def _phi_inputs() -> tuple[Any, ...]:
    import torch

    g = torch.Generator().manual_seed(0)
    state = torch.rand(BATCH, N_SEG, 3, generator=g)
    index = torch.randint(0, N_SEG, (BATCH, 2), generator=g)
    delta = torch.rand(BATCH, 2, 2, generator=g) * 0.03
    active = torch.rand(BATCH, 2, generator=g) > 0.3
    return state, index, delta, active


def w_phi(a: argparse.Namespace) -> dict[str, Any]:
    import torch

    from dlo_data.torch_data.features import grasp_targets, phi, phi_from_state

    torch.set_num_threads(1)
    s, i, d, act = _phi_inputs()
    buf = torch.empty(BATCH, N_SEG, 12)
    wall, cpu = _phi_rate(lambda: phi_from_state(s, i, d, act, out=buf))
    fresh, fresh_cpu = _phi_rate(lambda: phi_from_state(s, i, d, act))
    target = grasp_targets(s, i, d, act)
    _, alone_cpu = _phi_rate(lambda: phi(target, i, act, out=buf))
    return {"seconds": BATCH / wall, "transitions": BATCH, "rate": wall, "cpu_rate": cpu,
            "note": f"phi_from_state into a reused buffer (the loader's path), 1 thread: "
                    f"{cpu:,.0f} per CPU-s; fresh output each batch: {fresh:,.0f}/s wall, "
                    f"{fresh_cpu:,.0f} per CPU-s; phi alone (targets given, reused buffer): "
                    f"{alone_cpu:,.0f} per CPU-s"}


def w_anchor_phi(a: argparse.Namespace) -> dict[str, Any]:
    """Writing the same output (B, 70, 12) float32 from a ready buffer: the memory floor."""
    import torch

    torch.set_num_threads(1)
    src = torch.rand(BATCH, N_SEG, 12)
    wall, _ = _phi_rate(lambda: src.clone())
    return {"seconds": BATCH / wall, "label": "clone of a (4096,70,12) buffer"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def w_serve(a: argparse.Namespace) -> dict[str, Any]:
    """Start `dlo-data serve`, open the dataset by URL (mirror + sha256), read 200 episodes;
    the anchor (a plain urllib download of the same shard files) runs against the same server."""
    port = _free_port()
    env = dict(os.environ, DLO_DATA_CACHE=str(a.out / "remote-cache"))
    shutil.rmtree(a.out / "remote-cache", ignore_errors=True)
    srv = subprocess.Popen(
        [sys.executable, "-m", "dlo_data.cli", "serve", str(a.ds), "--port", str(port),
         "--log-level", "warning"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        base = f"http://127.0.0.1:{port}"
        t_start = time.perf_counter()
        while True:
            try:
                urllib.request.urlopen(f"{base}/api/datasets", timeout=2).read()
                break
            except OSError:
                if srv.poll() is not None or time.perf_counter() - t_start > 60:
                    err = srv.stderr.read().decode(errors="replace").strip().splitlines()
                    raise RuntimeError(f"server did not start: {err[-1] if err else '?'}") from None
                time.sleep(0.2)
        t_up = time.perf_counter() - t_start
        os.environ["DLO_DATA_CACHE"] = env["DLO_DATA_CACHE"]
        from dlo_data import open_dataset

        url = f"{base}/d/{a.ds.name}"
        t0 = time.perf_counter()
        ds = open_dataset(url)
        ids = ds.episode_ids[:: max(1, len(ds.episode_ids) // 200)][:200]
        total = 0
        for e in ids:
            total += ds.episode(int(e)).n_transitions
        dt = time.perf_counter() - t0
        manifest = json.loads(urllib.request.urlopen(f"{url}/manifest.json").read())
        t0 = time.perf_counter()
        for s in manifest["shards"]:
            with urllib.request.urlopen(f"{url}/{s['parquet']['path']}") as r:
                while r.read(1 << 22):
                    pass
        anchor = time.perf_counter() - t0
        return {"seconds": dt, "transitions": ds.n_transitions,
                "anchor": {"seconds": anchor, "label": "urllib GET of the shards"},
                "note": f"server up in {t_up:.1f} s; mirror + sha256 of all shards, "
                        f"then {len(ids)} episodes ({total:,} tr.) read"}
    finally:
        srv.terminate()
        try:
            srv.wait(10)
        except subprocess.TimeoutExpired:
            srv.kill()
            srv.wait()


WORKERS: dict[str, Callable[[argparse.Namespace], dict[str, Any]]] = {
    f.__name__[2:]: f for f in (
        w_write, w_anchor_write, w_anchor_read, w_anchor_hash_read, w_anchor_copy,
        w_anchor_rewrite, w_load_dataset, w_columns, w_epoch_transitions, w_epoch_windows,
        w_epoch_phi, w_anchor_gather1, w_anchor_gather10, w_phi, w_anchor_phi, w_serve)
}


# -- the parent: run each step in a subprocess, read its peak RSS ------------------------------
@dataclass
class Result:
    step: str
    seconds: float | None = None
    transitions: int | None = None
    rss: int | None = None  # bytes
    anchor_label: str = ""
    anchor_seconds: float | None = None
    goal: str = ""
    met: str = ""
    est_full: float | None = None
    error: str = ""
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    cpu: float | None = None  # user + system seconds of the step's process tree


def _jobs() -> int:
    """What `--jobs 0` (the default of validate, release, verify) gives: dlo_data.jobs."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return min(n, 8)


LAST_CPU_S: list[float] = [0.0]  # CPU seconds (user + system) of the last child's tree


def run_child(argv: list[str], timeout: float, env: dict[str, str]) -> tuple[int, float, int, str]:
    """(returncode, wall seconds, peak RSS bytes of the tree, last stderr line); the CPU
    seconds of the tree go to LAST_CPU_S (wall time on a shared machine follows its load)."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as err, tempfile.TemporaryFile() as out:
        p = subprocess.Popen(argv, stdout=out, stderr=err, env=env, cwd=REPO)
        deadline = t0 + timeout
        while True:
            pid, status, ru = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                p.kill()
                pid, status, ru = os.wait4(p.pid, 0)
                p.returncode = -9
                LAST_CPU_S[0] = ru.ru_utime + ru.ru_stime
                return -9, time.perf_counter() - t0, ru.ru_maxrss * 1024, f"timeout {timeout:.0f} s"
            time.sleep(0.05)
        p.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        LAST_CPU_S[0] = ru.ru_utime + ru.ru_stime
        err.seek(0)
        lines = [ln for ln in err.read().decode(errors="replace").splitlines() if ln.strip()]
        out.seek(0)
        if p.returncode != 0 and not lines:
            lines = [ln for ln in out.read().decode(errors="replace").splitlines() if ln.strip()]
        return p.returncode, wall, ru.ru_maxrss * 1024, lines[-1].strip() if lines else ""


class Rehearsal:
    def __init__(self, args: argparse.Namespace) -> None:
        self.a = args
        self.env = dict(os.environ, DLO_DATA_CACHE=str(args.out / "cache"),
                        HF_DATASETS_CACHE=str(args.out / "hf-cache"), HF_HUB_OFFLINE="1",
                        PYTHONPATH=os.pathsep.join(
                            [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
        self.results: list[Result] = []
        self.anchor_cpu: dict[str, float | None] = {}
        self.n_tr = args.episodes * T
        self.scale = FULL_EPISODES / args.episodes

    def worker(self, name: str, target: Path | None = None) -> tuple[dict[str, Any], int, str]:
        argv = [sys.executable, str(Path(__file__).resolve()), "--worker", name, "--out",
                str(self.a.out), "--episodes", str(self.a.episodes),
                *(["--shard-scale"] if self.a.shard_scale else []),
                "--mcap-encoding", self.a.mcap_encoding]
        if target is not None:
            argv += ["--target", str(target)]
        res_file = self.a.out / "results" / f"{name}.json"
        res_file.unlink(missing_ok=True)
        rc, wall, rss, err = run_child(argv + ["--result", str(res_file)], self.a.timeout,
                                       self.env)
        if rc != 0 or not res_file.exists():
            return {}, rss, err or f"exit {rc}"
        return json.loads(res_file.read_text()), rss, ""

    def cli(self, args: list[str]) -> tuple[float, int, str]:
        rc, wall, rss, err = run_child([sys.executable, "-m", "dlo_data.cli", *args],
                                       self.a.timeout, self.env)
        return wall, rss, ("" if rc == 0 else f"exit {rc}: {err}")

    def anchor(self, name: str, target: Path | None = None) -> tuple[str, float | None]:
        got, _, err = self.worker(name, target)
        if err:
            return f"{name} failed: {err}", None
        self.anchor_cpu[name] = got.get("cpu_seconds")
        return got.get("label", name), got["seconds"]

    def add(self, r: Result, goal: str = "", limit_s: float | None = None,
            min_rate: float | None = None, linear: bool = True) -> None:
        if r.seconds is not None and linear and self.scale > 1.0001:
            r.est_full = r.seconds * self.scale
        r.goal = goal
        checks = []
        if r.rss is not None:
            checks.append(r.rss < 4 * GIB)
        if r.error:
            r.met = "failed"
        elif r.seconds is not None:
            full = r.est_full if r.est_full is not None else r.seconds
            if limit_s is not None:
                checks.append(full <= limit_s)
            if min_rate is not None and r.transitions:
                checks.append(r.transitions / r.seconds >= min_rate)
            r.met = ("yes" if all(checks) else "NO") + (" (est.)" if r.est_full else "")
        self.results.append(r)
        print(f"  {r.step:28s} {fmt_s(r.seconds):>9s} s  rss {fmt_rss(r.rss):>9s}  "
              f"{r.error or r.note}", flush=True)

    # -- the steps ----------------------------------------------------------------------------
    def run(self) -> None:
        a = self.a
        ds, rel, exp = a.ds, a.release, a.out / "lerobot"
        steps = set(a.steps) if a.steps else None

        def want(s: str) -> bool:
            return steps is None or s in steps

        if want("write"):
            got, rss, err = self.worker("write")
            lab, anc = self.anchor("anchor_write")
            r = Result("write (Parquet + MCAP)", got.get("seconds"), got.get("transitions"), rss,
                       lab, anc, error=err, note=got.get("note", ""))
            if anc is not None:
                r.anchor_seconds = anc * self.n_tr / min(self.n_tr, 4000 * T)  # same size
                a_cpu = self.anchor_cpu.get("anchor_write")
                if a_cpu and got.get("cpu_seconds"):
                    a_cpu *= self.n_tr / min(self.n_tr, 4000 * T)
                    r.note += (f"; anchor {a_cpu:.1f} CPU-s "
                               f"({got['cpu_seconds'] / a_cpu:.1f}x per CPU-s)")
            self.add(r, ">= 50k tr/s", min_rate=50_000)
        lab, anc_read = self.anchor("anchor_read", ds)
        lab_h, anc_hash = self.anchor("anchor_hash_read", ds)
        for name, args_, goal, limit, linear, al, an in (
            ("validate --jobs 1", ["validate", str(ds), "--jobs", "1"], "(one process)", None,
             True, lab_h, anc_hash),
            (f"validate (default: --jobs {_jobs()})", ["validate", str(ds)], "<= 120 s", 120.0,
             True, lab_h, anc_hash),
            ("info", ["info", str(ds)], "", None, False, "", None),
            ("stats", ["stats", str(ds)], "", None, False, "", None),
            ("stats --recompute", ["stats", str(ds), "--recompute"], "", None, True, lab,
             anc_read),
            *([("validate --no-mcap", ["validate", str(ds), "--no-mcap"], "(diagnostic)", None,
                True, lab_h, anc_hash)] if a.diagnostics else []),
        ):
            if not want(name.split()[0]):
                continue
            wall, rss, err = self.cli(args_)
            cpu = LAST_CPU_S[0]
            note = (f"{cpu:.1f} CPU-s, {self.n_tr / cpu:,.0f} tr per CPU-s"
                    if linear and cpu > 0 and not err else "")
            self.add(Result(name, wall, self.n_tr if linear else None, rss, al, an, error=err,
                            note=note, cpu=cpu), goal, limit, linear=linear)
        shard_mb = ([] if shard_bytes(a) is None else
                    ["--shard-mb", f"{(shard_bytes(a) or 0) / (1 << 20):.3f}"])
        if want("release"):
            shutil.rmtree(rel, ignore_errors=True)
            wall, rss, err = self.cli(["release", str(ds), "--out", str(rel), "--no-figures",
                                       "--overwrite", *shard_mb])
            cpu = LAST_CPU_S[0]
            la, an = self.anchor("anchor_copy")
            self.add(Result("release (incl. its verify)", wall, self.n_tr, rss, la, an,
                            error=err, cpu=cpu), "release+verify <= 180 s")
            if a.diagnostics:
                nomcap = a.out / "release-no-mcap"
                wall, rss, err = self.cli(["release", str(ds), "--out", str(nomcap),
                                           "--no-figures", "--overwrite", "--no-mcap", *shard_mb])
                self.add(Result("release --no-mcap", wall, self.n_tr, rss, la, an, error=err,
                                cpu=LAST_CPU_S[0]), "(diagnostic)")
                shutil.rmtree(nomcap, ignore_errors=True)
        if want("verify"):
            wall, rss, err = self.cli(["verify", str(rel)])
            cpu = LAST_CPU_S[0]
            la, an = self.anchor("anchor_hash_read", rel) if rel.exists() else ("", None)
            self.add(Result("verify", wall, self.n_tr, rss, la, an, error=err, cpu=cpu,
                            note="after release: every file hashed, its full check reused"),
                     "release+verify <= 180 s")
            rs = [r for r in self.results if r.step in ("release (incl. its verify)", "verify")]
            if len(rs) == 2 and all(r.seconds for r in rs):
                tot = sum(r.est_full or r.seconds for r in rs)  # type: ignore[misc]
                for r in rs:
                    r.met = r.met.replace("yes", "yes" if tot <= 180 else "NO")
                    r.note = (f"release + verify {tot:.0f} s" + (" est." if self.scale > 1 else "")
                              + (f"; {r.note}" if r.note else ""))
            for name, extra in (("verify --full", []), *([("verify --full --no-mcap",
                                                            ["--no-mcap"])]
                                                          if a.diagnostics else [])):
                wall, rss, err = self.cli(["verify", str(rel), "--full", *extra])
                self.add(Result(name, wall, self.n_tr, rss, la, an, error=err, cpu=LAST_CPU_S[0],
                                note="every check again (a release not verified here before)"),
                         "(diagnostic)")
        if want("load_dataset"):
            got, rss, err = self.worker("load_dataset")
            la, an = self.anchor("anchor_read", rel / "data") if rel.exists() else ("", None)
            self.add(Result("datasets.load_dataset", got.get("seconds"), self.n_tr, rss, la, an,
                            error=err, note=got.get("note", "")))
        if want("loader"):
            shutil.rmtree(a.out / "cache", ignore_errors=True)
            got, rss, err = self.worker("columns")
            self.add(Result("loader: column cache build", got.get("seconds"), self.n_tr, rss,
                            lab, anc_read, error=err, note=got.get("note", "")))
            for step, worker, anchor, goal, limit in (
                ("epoch TransitionDataset", "epoch_transitions", "anchor_gather1", "<= 10 s",
                 10.0),
                ("epoch WindowDataset(10)", "epoch_windows", "anchor_gather10", "", None),
                ("epoch Transition+phi+norm", "epoch_phi", "anchor_gather1", "", None),
            ):
                got, rss, err = self.worker(worker)
                la, an = self.anchor(anchor)
                self.add(Result(step, got.get("seconds"), got.get("transitions"), rss, la, an,
                                error=err, note=got.get("note", "")), goal, limit)
        if want("phi"):
            got, rss, err = self.worker("phi")
            la, an = self.anchor("anchor_phi")
            r = Result("phi features (batch 4096)", got.get("seconds"), BATCH, rss, la, an,
                       error=err, note=got.get("note", ""))
            self.add(r, ">= 1 M/s (per CPU-s)", linear=False)
            if not err and got.get("cpu_rate", 0) < 1e6:
                r.met = "NO"
        if want("serve"):
            got, rss, err = self.worker("serve")
            anc = got.get("anchor", {})
            self.add(Result("serve + remote open", got.get("seconds"), got.get("transitions"),
                            rss, anc.get("label", ""), anc.get("seconds"), error=err,
                            note=got.get("note", "")))
        if want("export"):
            wall, rss, err = self.cli(["export", str(ds), "--format", "lerobot", "--out",
                                       str(exp), "--overwrite"])
            la, an = self.anchor("anchor_rewrite")
            self.add(Result("export --format lerobot", wall, self.n_tr, rss, la, an, error=err))


def fmt_s(s: float | None) -> str:
    if s is None:
        return "-"
    return f"{s:.4f}" if s < 0.1 else f"{s:.2f}" if s < 10 else f"{s:.0f}"


def fmt_rss(b: int | None) -> str:
    return "-" if b is None else f"{b / GIB:.2f} GiB" if b >= GIB / 4 else f"{b / 2**20:.0f} MiB"


def table(results: list[Result], scaled: bool) -> str:
    head = ["step", "seconds", "CPU s", "transitions/s", "peak RSS", "anchor", "ratio", "goal",
            "met?"]
    if scaled:
        head.insert(3, "full size s (est.)")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        rate = (f"{r.transitions / r.seconds:,.0f}" if r.seconds and r.transitions else "-")
        anc = f"{r.anchor_label} {fmt_s(r.anchor_seconds)} s" if r.anchor_seconds else "-"
        ratio = (f"{r.seconds / r.anchor_seconds:.1f}x" if r.seconds and r.anchor_seconds
                 else "-")
        secs = "failed: " + r.error if r.error else fmt_s(r.seconds)
        row = [r.step, secs, fmt_s(r.cpu), rate, fmt_rss(r.rss), anc, ratio, r.goal or "-",
               r.met or "-"]
        if scaled:
            row.insert(3, fmt_s(r.est_full) if r.est_full else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=FULL_EPISODES,
                    help=f"episodes of {T} transitions (default {FULL_EPISODES:,}, full size)")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temp dir)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--markdown", type=Path, help="also write the table here")
    ap.add_argument("--steps", nargs="+", help="subset: write validate info stats release "
                    "verify load_dataset loader phi serve export")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per step")
    ap.add_argument("--diagnostics", action="store_true",
                    help="also time validate and release without MCAP (where the time goes)")
    ap.add_argument("--shard-scale", action="store_true",
                    help="scale the shard size with --episodes (the dataset and the release "
                         "then have as many shards as at full size: what --jobs spreads over)")
    ap.add_argument("--mcap-encoding", choices=["protobuf", "json"], default="protobuf",
                    help="the MCAP twin's encoding (json: as before issue 34, for an A/B)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--target", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    if a.worker:
        a.ds, a.release = a.out / "ds", a.out / "release"
        got = WORKERS[a.worker](a)
        a.result.parent.mkdir(parents=True, exist_ok=True)
        a.result.write_text(json.dumps(got))
        return
    own = a.out is None
    a.out = (Path(tempfile.mkdtemp(prefix="dlo-full-scale-")) if own else a.out).resolve()
    a.out.mkdir(parents=True, exist_ok=True)
    a.ds, a.release = a.out / "ds", a.out / "release"
    t0 = time.perf_counter()
    print(f"full-scale rehearsal: {a.episodes:,} x {T} = {a.episodes * T:,} transitions "
          f"(synthetic, not physics) in {a.out}; {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}", flush=True)
    reh = Rehearsal(a)
    try:
        reh.run()
    finally:
        if not a.keep:
            shutil.rmtree(a.out, ignore_errors=True)
    scaled = reh.scale > 1.0001
    md = table(reh.results, scaled)
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / GIB
    foot = (f"\n{a.episodes:,} episodes x {T} = {a.episodes * T:,} transitions (synthetic); "
            f"{os.cpu_count()} CPUs, {mem:.0f} GiB RAM, load average at the end "
            f"{os.getloadavg()[0]:.1f}; total {time.perf_counter() - t0:.0f} s. Peak RSS: "
            "largest process of the step's tree (ru_maxrss). Goal for every step: peak RSS "
            "< 4 GiB." + (f" 'est.' = seconds x {reh.scale:.1f} (linear in size, not measured)."
                          if scaled else ""))
    print("\n" + md + "\n" + foot)
    if a.markdown:
        a.markdown.write_text(md + "\n" + foot + "\n")


if __name__ == "__main__":
    main()
