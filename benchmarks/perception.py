"""Perception accuracy and speed against the project's goals, on two rendered sets.

Success criteria, checked at the end of each set:
  median per-point error <= 2 mm, 95th percentile <= 5 mm (order-invariant), >= 97 % of frames
  traversed end to end (every point within 20 mm), 0 frames stored (ok or warn) with a point
  > 20 mm off; speed >= 30 frames/s per core at 640x480 (process CPU time, OpenCV on one thread),
  for perceive() alone and through `dlo-data ingest` (PNG decoding, checks, store writing).

Sets:
  renderer    the project's own renderer scenes (evaluation.evaluate: D435/D405, a 20 deg tilt)
  robustness  unseen-style frames (perception/robustness.py, docs/ingest.md 'Perception'):
              strong wood grain, tinted tables, +/-10 % light gradients, D405/D435 at
              0.45-0.80 m tilted 0-15 deg, 40 % self-crossings, z^2 depth noise

    python benchmarks/perception.py [--frames 200] [--seed 0] [--set both|renderer|robustness]
                                    [--ingest-frames 40]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

GOALS = {"median_mm": 2.0, "p95_mm": 5.0, "traversed": 0.97, "stored_wrong": 0,
         "fps_per_core": 30.0}


def _verdict(row: dict) -> str:
    acc = (row["median_mm"] <= GOALS["median_mm"] and row["p95_mm"] <= GOALS["p95_mm"]
           and row["traversed"] >= GOALS["traversed"] and row["stored_wrong"] == 0)
    fast = row["fps_per_core"] >= GOALS["fps_per_core"]
    return f"accuracy {'MET' if acc else 'NOT MET'}, speed {'MET' if fast else 'NOT MET'}"


def _print_row(name: str, row: dict) -> None:
    print(f"  {name:>22}: frames {row['frames']:4d}  median {row['median_mm']:5.2f} mm  "
          f"p95 {row['p95_mm']:6.2f} mm  traversed {row['traversed']:6.1%}  stored >20 mm off "
          f"{row['stored_wrong']}  ok/warn/fail {row['ok']}/{row['warn']}/{row['fail']}  "
          f"{row['fps_per_core']:5.1f} frames/s/core")


def run_robustness(n: int, seed: int) -> dict:
    from dlo_data.perception.evaluation import evaluate_robustness

    t = time.time()
    r = evaluate_robustness(n, seed)
    print(f"[robustness set] {n} frames, {time.time() - t:.0f} s wall incl. rendering")
    tags = r.tags
    total = r.table()
    _print_row("all", total)
    for name, sel in (
        ("strong wood grain", [t["strong_grain"] for t in tags]),
        ("mild / plain tables", [not t["strong_grain"] for t in tags]),
        ("with self-crossings", [t["crossings"] > 0 for t in tags]),
        ("D405 0.45-0.60 m", [t["camera"].startswith("d405") for t in tags]),
        ("D435 0.65-0.80 m", [t["camera"].startswith("d435") for t in tags]),
    ):
        sel = np.asarray(sel)
        if sel.any():
            _print_row(name, r.table(sel))
    for i in np.flatnonzero(~r.end_to_end()):
        t = tags[i]
        print(f"    frame {i}: {r.status[i]}, max error {r.errors_m[i].max() * 1000:.0f} mm, "
              f"{t['rope']} rope on {t['table']} (grain {t['grain']:.2f}), {t['camera']}: "
              f"{r.reasons[i][:90]}")
    print(f"  goals: {_verdict(total)}")
    return total


def run_renderer(n: int, seed: int) -> dict:
    from dlo_data.perception.evaluation import evaluate

    t = time.time()
    r = evaluate(n, seed=seed)
    print(f"[renderer set] {r.summary()}  ({time.time() - t:.0f} s wall incl. rendering)")
    e = r.errors_m
    kept = np.array([s != "fail" for s in r.status])
    end_to_end = e.max(axis=1) <= 0.020
    row = {"frames": r.n, "median_mm": r.median_mm(), "p95_mm": r.p95_mm(),
           "traversed": float(end_to_end.mean()), "stored_wrong": int((kept & ~end_to_end).sum()),
           "ok": r.status.count("ok"), "warn": r.status.count("warn"),
           "fail": r.status.count("fail"), "fps_per_core": r.frames_per_cpu_second()}
    _print_row("all", row)
    print(f"  goals: {_verdict(row)}")
    return row


def run_ingest(n: int, seed: int) -> float:
    """Frames/s per core of `dlo-data ingest` on one rgbd recording of robustness frames."""
    from dlo_data.ingest import ingest
    from dlo_data.ingest.images import encode_png
    from dlo_data.perception._deps import require
    from dlo_data.perception.camera import CameraModel
    from dlo_data.perception.robustness import robustness_frames

    require("cv2", "opencv-python-headless").setNumThreads(1)
    cam = CameraModel.preset("d435", height_m=0.75, tilt_deg=10.0)
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "src" / "episode_000"
        (rec / "color").mkdir(parents=True)
        (rec / "depth").mkdir()
        cam.to_json(rec / "camera.json")
        for k, rf in enumerate(robustness_frames(n, seed, camera=cam)):
            (rec / "color" / f"{k:06d}.png").write_bytes(encode_png(rf.frame.color))
            (rec / "depth" / f"{k:06d}.png").write_bytes(encode_png(rf.frame.depth))
        rows = [{"left_active": True, "left_index": 10, "left_delta": [0.01, 0.0],
                 "right_active": False, "right_index": 0, "right_delta": [0.0, 0.0]}
                for _ in range(n - 1)]
        (rec / "actions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        # one-off imports (OpenCV, scikit-image, pyarrow) are not per-frame work: load them first
        from dlo_data.perception import Perceiver
        from dlo_data.store import writer  # noqa: F401

        Perceiver("default")
        t0 = time.process_time()
        summary = ingest(rec.parent, Path(tmp) / "ds", fmt="rgbd", workers=1)
        cpu = time.process_time() - t0
    fps = n / cpu
    print(f"[ingest] {n} frames of one rgbd recording (640x480 PNG, robustness scenes): "
          f"{fps:.1f} frames/s per core ({cpu:.2f} s CPU), {summary.transitions} transitions "
          f"stored, rejected {dict(summary.rejected)}")
    return fps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", choices=("both", "renderer", "robustness"), default="both")
    ap.add_argument("--ingest-frames", type=int, default=40, help="0 = skip the ingest run")
    args = ap.parse_args(argv)
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} cores, python {platform.python_version()}")
    rows = []
    if args.set in ("both", "renderer"):
        rows.append(run_renderer(args.frames, args.seed))
    if args.set in ("both", "robustness"):
        rows.append(run_robustness(args.frames, args.seed))
    fps = run_ingest(args.ingest_frames, args.seed) if args.ingest_frames > 0 else None
    met = all("NOT" not in _verdict(r) for r in rows) and (fps is None or fps >= 30.0)
    print(f"all goals {'MET' if met else 'NOT MET'}")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
