"""Loader throughput: dlo-data vs HF `datasets` vs a plain PyTorch Dataset over pyarrow rows.

On the same shards, in one run: transitions/s and windows/s (k = 10) for batch sizes 32, 256 and
4096, with 0 and 2 DataLoader workers. Every loader shuffles. Throughput is steady state: the
clock starts after the first batch (worker start-up excluded) and runs for `--seconds` per cell.
Torch runs with one intra-op thread, so the 0-worker figures are one core.

Success criteria (the loader goals; measured results in docs/loaders.md): ours >= 1,000,000
transitions/s at batch 4096 with 0 workers, and >= 20x HF `datasets` at the same batch size. The
script prints both checks.

    python benchmarks/loader.py                      # builds 2,000 x 56 synthetic episodes
    python benchmarks/loader.py --root /data/sim     # an existing dataset

Against another tree, side by side in one run (`benchmarks/_side_by_side.py`): the column
cache build and dlo-data's 0-worker throughput (transitions, transitions + phi + normaliser,
windows) at the largest `--batches`, wall and per CPU-second, each tree's `dlo_data` running
this same script on a dataset it wrote itself, alternating, median of the paired ratios:

    python benchmarks/loader.py --episodes 500 --batches 256 4096 --against 7cb8f94 --rounds 7
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from dlo_data.torch_data import BatchSampler, TransitionDataset, WindowDataset, make_loader  # noqa: E402
from dlo_data.torch_data.collate import passthrough  # noqa: E402
from dlo_data.torch_data.hf import (  # noqa: E402
    hf_transition_batch,
    hf_transition_rows,
    load_hf_dataset,
    parquet_files,
)

K = 10
N = 70
ACTION_COLUMNS = [f"{h}_{c}" for h in ("left", "right") for c in ("active", "index", "delta")]


def build(root: Path, episodes: int, transitions: int) -> float:
    from loader_fixtures import make_records, write_dataset

    t0 = time.perf_counter()
    chunk = 250
    recs = []
    for c in range(0, episodes, chunk):
        recs += make_records(min(chunk, episodes - c), transitions, seed=c, first_id=c)
    write_dataset(root, recs)
    return time.perf_counter() - t0


def window_rows(trans_rows: np.ndarray, episode_of: np.ndarray, k: int) -> np.ndarray:
    """Rows r such that r .. r+k-1 are transitions of one episode."""
    ok = np.zeros(len(trans_rows), dtype=bool)
    if len(trans_rows) >= k:
        same = (trans_rows[k - 1 :] - trans_rows[: len(trans_rows) - k + 1] == k - 1) & (
            episode_of[k - 1 :] == episode_of[: len(trans_rows) - k + 1])
        ok[: len(same)] = same
    return trans_rows[ok]


# -- HF datasets: the fastest way it offers, a batched read of a torch-formatted dataset -----
class HFBatches(Dataset):
    def __init__(self, hf_torch, starts: np.ndarray, k: int | None) -> None:
        self.starts, self.k = starts, k
        self.hf = hf_torch.select_columns(["episode_id", "step", "state", *ACTION_COLUMNS])
        self.state_only = hf_torch.select_columns(["state"])
        self.actions = hf_torch.select_columns(ACTION_COLUMNS)

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, pos):
        rows = self.starts[np.asarray(pos)]
        if self.k is None:
            return hf_transition_batch(self.hf, rows)
        flat = (rows[:, None] + np.arange(self.k + 1)).reshape(-1)
        states = self.state_only[flat.tolist()]["state"].reshape(len(rows), self.k + 1, N, 3)
        act = self.actions[(rows[:, None] + np.arange(self.k)).reshape(-1).tolist()]
        return {"states": states, **act}


# -- plain PyTorch Dataset over pyarrow rows, default collate --------------------------------
class ArrowRows(Dataset):
    def __init__(self, table: pa.Table, starts: np.ndarray, k: int | None) -> None:
        self.table, self.starts, self.k = table, starts, k
        self.state = table.column("state")
        self.cols = {c: table.column(c) for c in
                     ("left_active", "left_index", "left_delta", "right_active", "right_index",
                      "right_delta")}

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int):
        r = int(self.starts[i])
        if self.k is None:
            s = self.state[r].values.to_numpy().reshape(N, 3)
            s1 = self.state[r + 1].values.to_numpy().reshape(N, 3)
            item = {"state": torch.from_numpy(s), "next_state": torch.from_numpy(s1)}
            for name, c in self.cols.items():
                v = c[r]
                item[name] = torch.as_tensor(v.values.to_numpy() if hasattr(v, "values")
                                             else v.as_py())
            return item
        t = self.table.slice(r, self.k + 1)
        st = t.column("state").combine_chunks().values.to_numpy().reshape(self.k + 1, N, 3)
        d = t.column("left_delta").combine_chunks().values.to_numpy(zero_copy_only=False)
        return {"states": torch.from_numpy(st.copy()),
                "left_delta": torch.from_numpy(d[: 2 * self.k].reshape(self.k, 2).copy())}


def throughput(make: Callable[[], Iterable], seconds: float) -> tuple[float, float]:
    """(items per wall second, items per CPU second of this process) over whole epochs.

    Epochs are re-iterated until `seconds` pass; the first batch is excluded. The CPU-second
    figure is the one-core rate even on a shared machine; it means little with workers, whose
    time this process does not see.
    """
    loader = make()
    n, t0, c0, epoch = 0, None, 0.0, 0
    while True:
        sampler = getattr(loader, "sampler", None)
        if hasattr(sampler, "set_epoch"):
            sampler.set_epoch(epoch)
        for b in loader:
            if t0 is None:  # worker start-up and first fetch excluded
                t0, c0 = time.perf_counter(), time.process_time()
                continue
            n += next(iter(b.values())).shape[0]
            if time.perf_counter() - t0 >= seconds:
                return n / (time.perf_counter() - t0), n / max(time.process_time() - c0, 1e-9)
        epoch += 1


class _Synced:
    """Wraps a device loader so the clock sees finished GPU work (no-op off CUDA)."""

    def __init__(self, loader, device: torch.device) -> None:
        self.loader, self.sampler = loader, loader.sampler
        self.cuda = device.type == "cuda"

    def __iter__(self):
        for b in self.loader:
            if self.cuda:
                torch.cuda.synchronize()
            yield b


def measure(args: argparse.Namespace, work: Path) -> dict[str, float]:
    """One round of the side-by-side comparison with only the API every compared tree has: the
    dataset is written once per tree (kept in `work` between rounds, not timed), the column
    cache is built afresh each round (timed), then each 0-worker dlo-data cell for `--seconds`."""
    from _side_by_side import imported_from

    root = work / "ds"
    if not (root / "manifest.json").exists():
        shutil.rmtree(root, ignore_errors=True)
        build(root, args.episodes, args.transitions)
    cache = work / "cache"
    shutil.rmtree(cache, ignore_errors=True)
    got: dict[str, float] = {}
    w0, c0 = time.perf_counter(), time.process_time()
    trans = TransitionDataset(root, cache_dir=cache)
    trans.columns()
    windows = WindowDataset(root, K, cache_dir=cache)
    phi = TransitionDataset(root, cache_dir=cache, features=("phi",), normalizer=True)
    got["column cache wall_s"] = time.perf_counter() - w0
    got["column cache cpu_s"] = time.process_time() - c0
    for what, ds in (("transitions", trans), ("trans.+phi,norm", phi), (f"windows k={K}", windows)):
        for b in args.batches:
            r, c = throughput(lambda ds=ds, b=b: make_loader(ds, b, seed=0), args.seconds)
            got[f"{what} b={b} /s"] = r
            got[f"{what} b={b} /cpu-s"] = c
    shutil.rmtree(cache, ignore_errors=True)
    got["dlo_data_from"] = imported_from()  # type: ignore[assignment]
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, help="existing dataset folder (default: synthetic)")
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--transitions", type=int, default=56)
    ap.add_argument("--seconds", type=float, default=1.0, help="measuring time per cell")
    ap.add_argument("--batches", type=int, nargs="+", default=[32, 256, 4096])
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--device", default=None, help="also time the device-resident path (cuda)")
    ap.add_argument("--loaders", nargs="+", default=["dlo-data", "hf datasets", "pyarrow rows"],
                    help="subset of loaders to time (the ratio needs dlo-data and hf datasets)")
    ap.add_argument("--against", metavar="REF", help="a git ref or folder: compare dlo-data's "
                    "loader with it side by side (benchmarks/_side_by_side.py)")
    ap.add_argument("--rounds", type=int, default=7, help="rounds per tree with --against")
    ap.add_argument("--measure-json", type=Path, metavar="DIR", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.measure_json is not None:  # one round of a side-by-side run, as a child
        print(json.dumps(measure(args, args.measure_json)))
        return
    if args.against is not None:
        from _side_by_side import compare

        argv = ["--episodes", str(args.episodes), "--transitions", str(args.transitions),
                "--seconds", str(args.seconds), "--batches", *map(str, args.batches)]
        work = Path(tempfile.mkdtemp(prefix="dlo-bench-sbs-"))
        try:
            sys.exit(compare(Path(__file__).resolve(), args.against, argv, args.rounds, work))
        finally:
            shutil.rmtree(work, ignore_errors=True)
    t_start = time.perf_counter()
    print(f"load average (1, 5, 15 min) at the start: {os.getloadavg()}; "
          f"{os.cpu_count()} CPUs; torch threads 1")
    tmp = Path(tempfile.mkdtemp(prefix="dlo-bench-"))
    try:
        root = args.root
        if root is None:
            root = tmp / "ds"
            dt = build(root, args.episodes, args.transitions)
            print(f"built {args.episodes} x {args.transitions} synthetic episodes in {dt:.1f} s")
        cache = tmp / "cache"
        t0 = time.perf_counter()
        ours_t = TransitionDataset(root, cache_dir=cache)
        ours_t.columns()
        ours_w = WindowDataset(root, K, cache_dir=cache)
        ours_phi = TransitionDataset(root, cache_dir=cache, features=("phi",), normalizer=True)
        print(f"dlo-data column cache: {time.perf_counter() - t0:.2f} s, "
              f"{len(ours_t):,} transitions, {len(ours_w):,} windows (k={K})")
        hf = None
        if "hf datasets" in args.loaders:
            t0 = time.perf_counter()
            hf = load_hf_dataset(root, cache_dir=tmp / "hf").with_format("torch")
            print(f"HF load_dataset('parquet'): {time.perf_counter() - t0:.2f} s")
        table = pa.concat_tables([pq.read_table(f) for f in parquet_files(root)])
        trows = hf_transition_rows(root)
        ep = table.column("episode_id").to_numpy()[trows]
        wrows = window_rows(trows, ep, K)
        assert len(wrows) == len(ours_w) and len(trows) == len(ours_t)

        def ours(ds):
            return lambda b, w: make_loader(ds, b, seed=0, num_workers=w,
                                           persistent_workers=w > 0)

        def hf_loader(starts, k):
            def make(b, w):
                ds = HFBatches(hf, starts, k)
                return DataLoader(ds, sampler=BatchSampler(len(ds), b, seed=0), batch_size=None,
                                  collate_fn=passthrough, num_workers=w,
                                  persistent_workers=w > 0)
            return make

        def arrow_loader(starts, k):
            return lambda b, w: DataLoader(ArrowRows(table, starts, k), batch_size=b,
                                           shuffle=True, num_workers=w,
                                           persistent_workers=w > 0)

        loaders = {
            "transitions": {"dlo-data": ours(ours_t), "hf datasets": hf_loader(trows, None),
                            "pyarrow rows": arrow_loader(trows, None)},
            "trans.+phi,norm": {"dlo-data": ours(ours_phi)},
            f"windows k={K}": {"dlo-data": ours(ours_w), "hf datasets": hf_loader(wrows, K),
                               "pyarrow rows": arrow_loader(wrows, K)},
        }
        results: dict[tuple[str, str, int, int], float] = {}
        cpu: dict[tuple[str, str, int, int], float] = {}
        for what, group in loaders.items():
            for name, make in group.items():
                if name not in args.loaders:
                    continue
                for w in args.workers:
                    for b in args.batches:
                        r, c = throughput(lambda make=make, b=b, w=w: make(b, w), args.seconds)
                        results[(what, name, b, w)] = r
                        cpu[(what, name, b, w)] = c
                        print(f"  {what:14s} {name:13s} batch {b:5d} workers {w}: {r:12,.0f}/s "
                              f"({c:,.0f} per CPU-second)", flush=True)
        if args.device:
            from dlo_data.torch_data import DeviceDataset, DeviceLoader

            # the same three datasets as the CPU loaders, phi and normalisation included:
            # gathered, featurised and normalised on the device
            for what, ds in (("transitions", ours_t), ("trans.+phi,norm", ours_phi),
                             (f"windows k={K}", ours_w)):
                dev = DeviceDataset(ds, args.device)
                for b in args.batches:
                    def make(dev=dev, b=b):
                        return _Synced(DeviceLoader(dev, b, seed=0), dev.device)
                    r, c = throughput(make, args.seconds)
                    results[(what, f"on {args.device}", b, 0)] = r
                    cpu[(what, f"on {args.device}", b, 0)] = c
                    print(f"  {what:14s} {'on ' + args.device:13s} batch {b:5d}: {r:12,.0f}/s "
                          f"({c:,.0f} per CPU-second of the host)", flush=True)

        names = sorted({k[1] for k in results}, key=lambda s: (s != "dlo-data", s))
        for title, table, ws in (("items per wall-clock second", results, args.workers),
                                 ("items per CPU-second of the loading process (0 workers)", cpu,
                                  [0])):
            if 0 not in args.workers and table is cpu:
                continue
            print(f"\n{title}")
            print(f"{'':16s}{'loader':14s}" + "".join(
                f"{f'b={b} w={w}':>13s}" for w in ws for b in args.batches))
            for what in loaders:
                for name in names:
                    cells = [table.get((what, name, b, w)) for w in ws for b in args.batches]
                    if all(c is None for c in cells):
                        continue
                    print(f"{what:16s}{name:14s}" + "".join(
                        f"{c:13,.0f}" if c is not None else f"{'-':>13s}" for c in cells))
        b = max(args.batches)
        key = ("transitions", "dlo-data", b, 0)
        hkey = ("transitions", "hf datasets", b, 0)
        if key in results:
            print(f"\nbatch {b}, 0 workers: dlo-data {results[key]:,.0f} transitions/s wall, "
                  f"{cpu[key]:,.0f} per CPU-second (goal 1,000,000 on one core: "
                  f"{'met' if max(results[key], cpu[key]) >= 1e6 else 'NOT met'})")
        if key in results and hkey in results:
            wk, whk = (f"windows k={K}", "dlo-data", b, 0), (f"windows k={K}", "hf datasets", b, 0)
            for name, t in (("wall", results), ("CPU", cpu)):
                ratio = t[key] / t[hkey]
                print(f"  {name}: {ratio:.0f}x HF datasets on transitions (goal 20x: "
                      f"{'met' if ratio >= 20 else 'NOT met'}), {t[wk] / t[whk]:.0f}x on windows")
        print(f"load average (1, 5, 15 min) at the end: {os.getloadavg()}")
        print(f"total benchmark time {time.perf_counter() - t_start:.0f} s")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
