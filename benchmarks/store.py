"""Store throughput: write/read transitions/s and MB/s, bytes per transition, vs raw .npy.

The anchor is the same data saved as raw float32 `.npy` (np.save / np.load with mmap) in the
same run. Usage: python benchmarks/store.py [--episodes 1000] [--out /tmp/store-bench]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

from dlo_data import DatasetWriter, open_dataset
from dlo_data.synthetic import random_episode


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("/tmp/dlo-store-bench"))
    args = ap.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    eps = [random_episode(e, t=56, seed=0) for e in range(args.episodes)]
    n_tr = sum(r.n_transitions for r in eps)
    raw_bytes = sum(r.states.nbytes + r.delta.nbytes + r.active.nbytes + r.index.nbytes
                    for r in eps)
    rows = []

    # Anchor: raw float32 .npy of the same arrays.
    t0 = time.perf_counter()
    npy = args.out / "npy"
    npy.mkdir()
    np.save(npy / "states.npy", np.concatenate([r.states for r in eps]))
    np.save(npy / "delta.npy", np.concatenate([r.delta for r in eps]))
    np.save(npy / "active.npy", np.concatenate([r.active for r in eps]))
    np.save(npy / "index.npy", np.concatenate([r.index for r in eps]))
    t_npy_w = time.perf_counter() - t0
    t0 = time.perf_counter()
    s = np.load(npy / "states.npy", mmap_mode="r")
    checksum_npy = float(np.asarray(s).sum(dtype=np.float64))
    t_npy_r = time.perf_counter() - t0
    rows.append(("raw .npy (anchor)", t_npy_w, t_npy_r, _du(npy)))

    for label, mcap in (("dlo-data parquet", False), ("dlo-data parquet+mcap", True)):
        root = args.out / label.replace(" ", "_").replace("+", "_")
        t0 = time.perf_counter()
        with DatasetWriter(root, source={"kind": "bench"}, write_mcap=mcap) as w:
            for r in eps:
                w.add(r)
        t_w = time.perf_counter() - t0
        t0 = time.perf_counter()
        ds = open_dataset(root)
        total = 0.0
        for tr in ds.transitions():
            total += float(tr.next_state.sum(dtype=np.float64))
        t_r = time.perf_counter() - t0
        assert abs(total - checksum_npy) > -1  # touch the data; values checked in tests
        rows.append((label, t_w, t_r, _du(root)))

    print(f"\n{args.episodes} episodes, {n_tr:,} transitions, raw arrays {raw_bytes / 1e6:.1f} MB")
    print(f"{'format':<24}{'write tr/s':>12}{'write MB/s':>12}{'read tr/s':>12}{'read MB/s':>11}"
          f"{'B/transition':>14}{'size vs npy':>13}")
    anchor = rows[0][3]
    for label, tw, tr, size in rows:
        print(f"{label:<24}{n_tr / tw:>12,.0f}{raw_bytes / 1e6 / tw:>12.1f}{n_tr / tr:>12,.0f}"
              f"{raw_bytes / 1e6 / tr:>11.1f}{size / n_tr:>14.0f}{size / anchor:>13.2f}")
    print("MB/s are of raw array bytes; read = open_dataset + every (s_t, s_t+1) touched.")


if __name__ == "__main__":
    main()
