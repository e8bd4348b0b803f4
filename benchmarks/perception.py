"""Perception accuracy and speed on rendered frames of random rope states, against set goals.

Success criteria (the project's accuracy and speed goals for perception), checked at the end:
  median per-point error <= 2 mm, 95th percentile <= 5 mm (order-invariant), traversal >= 97 %
  of frames, on >= 200 states including self-crossings; speed goal >= 30 frames/s per core at
  640x480 (process CPU time of perceive(), OpenCV limited to one thread).

    python benchmarks/perception.py [--frames 200] [--seed 0] [--grippers 0.5]

Also prints a second run where half the lifted states carry a gripper occluding the grasp point
(not part of the goals: an occluded stretch is bridged, not seen).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from dlo_data.perception.evaluation import evaluate

GOALS = {"median_mm": 2.0, "p95_mm": 5.0, "traversal": 0.97, "fps_per_core": 30.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--grippers", type=float, default=0.5,
                    help="share of lifted states with a gripper, second run (0 = skip)")
    args = ap.parse_args(argv)
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} cores, python {platform.python_version()}")
    t = time.time()
    r = evaluate(args.frames, seed=args.seed, profile=args.profile)
    print(f"[no occlusion] {r.summary()}  ({time.time() - t:.0f} s wall incl. rendering)")
    for cam in sorted(set(r.camera)):
        sel = np.array([c == cam for c in r.camera])
        e = r.errors_m[sel] * 1000
        print(f"  {cam:>16}: frames {int(sel.sum())}, median {np.median(e):.2f} mm, "
              f"p95 {np.percentile(e, 95):.2f} mm, traversal {r.traversed[sel].mean():.1%}")
    for name, sel in (("with self-crossings", r.crossings > 0), ("lifted", r.lifted)):
        if sel.any():
            e = r.errors_m[sel] * 1000
            print(f"  {name:>16}: frames {int(sel.sum())}, median {np.median(e):.2f} mm, "
                  f"p95 {np.percentile(e, 95):.2f} mm")
    got = {"median_mm": r.median_mm(), "p95_mm": r.p95_mm(), "traversal": r.traversal_rate(),
           "fps_per_core": r.frames_per_cpu_second()}
    ok = (got["median_mm"] <= GOALS["median_mm"] and got["p95_mm"] <= GOALS["p95_mm"]
          and got["traversal"] >= GOALS["traversal"])
    print("goals: " + ", ".join(
        f"{k} {got[k]:.2f} ({'<=' if k.endswith('mm') else '>='} {v})" for k, v in GOALS.items())
        + f" -> accuracy {'MET' if ok else 'NOT MET'}, speed "
        f"{'MET' if got['fps_per_core'] >= GOALS['fps_per_core'] else 'NOT MET'}")
    if args.grippers > 0:
        g = evaluate(args.frames, seed=args.seed + 1, profile=args.profile,
                     gripper_share=args.grippers)
        print(f"[gripper occlusion on {args.grippers:.0%} of lifted states] {g.summary()}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
