"""Store throughput: write/read transitions/s and MB/s, bytes per transition, vs raw .npy.

The anchor is the same data saved as raw float32 `.npy` (np.save / np.load with mmap) in the
same run. Also the cost of read checksums: the same data written with and without them, read
the same way. The MCAP twin in protobuf (the default) and in JSON (before issue 34), with
its size against the Parquet shards. Usage:
python benchmarks/store.py [--episodes 1000] [--out /tmp/store-bench]

Against another tree, side by side in one run (`benchmarks/_side_by_side.py`): write (Parquet
+ MCAP twin, the default, and Parquet alone), read and decode, wall and CPU seconds, each
tree's `dlo_data` running this same script, alternating, median of the paired ratios:
python benchmarks/store.py --episodes 300 --against 7cb8f94 --rounds 7
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from dlo_data import DatasetWriter, open_dataset
from dlo_data.records import EpisodeRecord
from dlo_data.synthetic import random_episode


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def with_every_diagnostic(rec: EpisodeRecord, rng: np.random.Generator) -> EpisodeRecord:
    """`rec` with every diagnostic of the schema filled, as a generated episode has them (the
    synthetic one has two): what `/rope/columns` carries for simulated data."""
    from dlo_data.records import DIAGNOSTIC_SHAPES
    from dlo_data.schema import current_schema

    t = rec.n_transitions
    for name, shape in DIAGNOSTIC_SHAPES.items():
        if current_schema().field(name).type == "bool":
            rec.diagnostics[name] = rng.random((t, *shape)) < 0.1
        else:
            rec.diagnostics[name] = rng.uniform(0, 0.5, (t, *shape)).astype(np.float32)
    return rec


def measure(episodes: int, out: Path, full: bool) -> dict[str, float]:
    """One round of the side-by-side comparison, with only the API every compared tree has
    (`DatasetWriter(write_mcap=)`, `open_dataset`, `transitions`, `blocks`): wall and CPU
    seconds of the default write (Parquet + MCAP twin), a Parquet-only write, a read of every
    transition and a decode of every row group (those two best of 3: they are short). `full`:
    every diagnostic filled."""
    from _side_by_side import imported_from

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    rng = np.random.default_rng(0)
    eps = [random_episode(e, t=56, seed=0) for e in range(episodes)]
    if full:
        eps = [with_every_diagnostic(r, rng) for r in eps]
    got: dict[str, float] = {}

    def timed(name: str, fn, best_of: int = 1) -> None:  # noqa: ANN001 - a thunk
        """Wall and CPU seconds of `fn`, the least of `best_of` calls (reads are short)."""
        walls, cpus = [], []
        for _ in range(best_of):
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
        got[f"{name} wall_s"], got[f"{name} cpu_s"] = min(walls), min(cpus)

    def write(root: Path, mcap: bool) -> None:
        with DatasetWriter(root, source={"kind": "bench"}, write_mcap=mcap) as w:
            for r in eps:
                w.add(r)

    def read(root: Path) -> None:
        for tr in open_dataset(root).transitions():
            float(tr.next_state.sum(dtype=np.float64))

    def decode(root: Path) -> None:
        ds = open_dataset(root)
        for s in ds.manifest.shards:
            ds.blocks(s.id)

    timed("write parquet+mcap", lambda: write(out / "both", True))
    timed("write parquet", lambda: write(out / "parquet", False))
    timed("read", lambda: read(out / "both"), best_of=3)
    timed("decode", lambda: decode(out / "both"), best_of=3)
    got["dlo_data_from"] = imported_from()  # type: ignore[assignment]
    shutil.rmtree(out, ignore_errors=True)
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("/tmp/dlo-store-bench"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--against", metavar="REF", help="a git ref or folder: compare with it "
                    "side by side (benchmarks/_side_by_side.py) instead of the full table")
    ap.add_argument("--rounds", type=int, default=7, help="rounds per tree with --against")
    ap.add_argument("--every-diagnostic", action="store_true", help="with --against: fill every "
                    "diagnostic column, as generated data has them (synthetic episodes have 2)")
    ap.add_argument("--measure-json", type=Path, metavar="DIR", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure_json is not None:  # one round of a side-by-side run, as a child
        print(json.dumps(measure(args.episodes, args.measure_json, args.every_diagnostic)))
        return
    if args.against is not None:
        from _side_by_side import compare

        argv = ["--episodes", str(args.episodes)] + (
            ["--every-diagnostic"] if args.every_diagnostic else [])
        sys.exit(compare(Path(__file__).resolve(), args.against, argv, args.rounds, args.out))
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

    def read(root: Path) -> float:
        """open_dataset + every transition touched."""
        t0 = time.perf_counter()
        total = 0.0
        for tr in open_dataset(root).transitions():
            total += float(tr.next_state.sum(dtype=np.float64))
        assert abs(total - checksum_npy) > -1  # touch the data; values checked in tests
        return time.perf_counter() - t0

    def decode(root: Path) -> float:
        """open_dataset + every row group decoded (no Python per episode): the checked part."""
        t0 = time.perf_counter()
        ds = open_dataset(root)
        for s in ds.manifest.shards:
            ds.blocks(s.id)
        return time.perf_counter() - t0

    variants = (("dlo-data parquet", False, True, "protobuf"),
                ("parquet, no read checksums", False, False, "protobuf"),
                ("dlo-data parquet+mcap", True, True, "protobuf"),
                ("parquet+mcap json (before)", True, True, "json"))
    written = []
    mcap_bytes = {}
    for label, mcap, checksums, encoding in variants:
        root = args.out / (label.replace(" ", "_").replace("+", "_").replace(",", "")
                           .replace("(", "").replace(")", ""))
        t0 = time.perf_counter()
        with DatasetWriter(root, source={"kind": "bench"}, write_mcap=mcap,
                           checksums=checksums, mcap_encoding=encoding) as w:
            for r in eps:
                w.add(r)
        written.append((label, root, time.perf_counter() - t0))
        if mcap:
            mcap_bytes[label] = (sum(p.stat().st_size for p in root.rglob("*.mcap")),
                                 sum(p.stat().st_size for p in root.rglob("*.parquet")))
    # reads interleaved across variants, best of --repeats: the CPUs are shared
    reads = {label: float("inf") for label, _, _ in written}
    decodes = dict(reads)
    for _ in range(args.repeats):
        for label, root, _ in written:
            reads[label] = min(reads[label], read(root))
            decodes[label] = min(decodes[label], decode(root))
    for label, root, t_w in written:
        rows.append((label, t_w, reads[label], _du(root)))

    print(f"\n{args.episodes} episodes, {n_tr:,} transitions, raw arrays {raw_bytes / 1e6:.1f} MB")
    print(f"{'format':<28}{'write tr/s':>12}{'write MB/s':>12}{'read tr/s':>12}{'read MB/s':>11}"
          f"{'B/transition':>14}{'size vs npy':>13}")
    anchor = rows[0][3]
    for label, tw, tr, size in rows:
        print(f"{label:<28}{n_tr / tw:>12,.0f}{raw_bytes / 1e6 / tw:>12.1f}{n_tr / tr:>12,.0f}"
              f"{raw_bytes / 1e6 / tr:>11.1f}{size / n_tr:>14.0f}{size / anchor:>13.2f}")
    print("MB/s are of raw array bytes; read = open_dataset + every (s_t, s_t+1) touched.")
    for label, (mc, pq_bytes) in mcap_bytes.items():
        print(f"{label}: MCAP {mc / 1e6:.2f} MB = {mc / pq_bytes:.2f}x its Parquet "
              f"({pq_bytes / 1e6:.2f} MB)")
    # Checksum cost alone: the CRC-32 pass over every row group and footer, without decoding,
    # against decoding the same shards (interleaved, best of N: the CPUs are shared).
    from dlo_data.store.checksums import check_footer_of
    from dlo_data.store.shard_reader import GroupChecker, ShardReader

    root = args.out / "dlo-data_parquet"
    ds = open_dataset(root)
    shards = [(ds.shard_path(s.id), s.footer_crc32) for s in ds.manifest.shards]
    t_crc = t_dec = float("inf")
    for _ in range(args.repeats * 3):
        t0 = time.perf_counter()
        for path, footer in shards:
            check_footer_of(path, footer)
            with ShardReader(path) as reader:
                checker = GroupChecker(reader.file, path, footer_crc32=footer)
                for g in range(len(checker.spans or [])):
                    checker.check(g)
                checker.close()
        t_crc = min(t_crc, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for path, _ in shards:
            with ShardReader(path) as reader:  # read_group would check the CRC-32s again
                for g in range(reader.num_row_groups):
                    reader.file.read_row_group(g)
        t_dec = min(t_dec, time.perf_counter() - t0)
    for what, times in (("read", reads), ("decode", decodes)):
        with_, without = times["dlo-data parquet"], times["parquet, no read checksums"]
        print(f"read checksums, {what}: {with_:.3f} s vs {without:.3f} s without, ratio "
              f"{with_ / without:.3f} (best of {args.repeats})")
    print(f"read checksums alone: CRC-32 pass {t_crc * 1e3:.1f} ms vs decode {t_dec * 1e3:.1f} ms "
          f"of the same shards: +{t_crc / t_dec * 100:.1f}% (best of {args.repeats * 3})")

if __name__ == "__main__":
    main()
