"""Evidence for reading Table I's "stiffness 0.005": both Newton 1.8 readings side by side.

Runs the same episodes (same shapes, same actions) under
  rigidity_EI: bend_stiffness = 0.005 N m^2 / 0.01 m = 0.5 N m/rad per joint (bend_damping 1e-2)
  per_joint  : bend_stiffness = 0.005 N m/rad per joint                      (bend_damping 1e-4)
and prints grasp accuracy (settled segment vs commanded target), release-to-rest drift, settle
time, time-outs, how kinked the resting rope is (largest joint bend angle per episode) and the
share of neighbour spacings off by more than the dataset's 2 % (centre spacing is L cos(bend / 2),
so 2 % caps a joint's bend at 23 degrees), and the per-step displacement (mean over segments of
|s_t+1 - s_t|, mean and p90 over transitions). Episodes are kept even when they break the rules.

    python benchmarks/stiffness.py --episodes 4 --transitions 4
    python benchmarks/stiffness.py --device cuda:0 --episodes 64 --transitions 6 \
        --compare solver.path=fused          # the fused solver path on the same grasps
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("WARP_CACHE_PATH", str(Path.home() / ".cache" / "dlo-data-warp"))

VARIANTS = {
    "rigidity_EI": {"bend_stiffness_convention": "rigidity_EI", "bend_damping": 1.0e-2},
    "per_joint": {"bend_stiffness_convention": "per_joint", "bend_damping": 1.0e-4},
}


def bend_angles(states):
    import numpy as np

    t = np.diff(states.astype(np.float64), axis=1)
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    cos = np.clip((t[:, 1:] * t[:, :-1]).sum(-1), -1, 1)
    return np.degrees(np.arccos(cos))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--transitions", type=int, default=4)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--compare", action="append", default=[], metavar="SEC.KEY=V[,SEC.KEY=V]",
                    help="instead of the two stiffness readings, compare forwarddlo with these "
                         "overrides (e.g. solver.substeps=6,solver.iterations=5); repeatable")
    a = ap.parse_args()
    import numpy as np

    from dlo_data.sim.generate import warp_setup

    warp_setup()  # our kernel cache, no banner
    from dlo_data.errors import RecipeError
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes
    from dlo_data.sim.recipe import load_recipe, with_overrides

    base = dataclasses.replace(load_recipe("forwarddlo"), transitions=a.transitions)
    if a.compare:
        try:
            variants = {"forwarddlo": base} | {c: with_overrides(base, c.split(","))
                                               for c in a.compare}
        except RecipeError as exc:
            sys.exit(f"error: {exc}")
    else:
        variants = {n: dataclasses.replace(base, rope=dataclasses.replace(base.rope, **kw))
                    for n, kw in VARIANTS.items()}
    rows = []
    for name, recipe in variants.items():
        runner = BatchRunner(recipe, a.episodes, a.device)
        recs = list(run_episodes(recipe, 0, range(a.episodes), runner, check=False))
        rules = recipe.rules()
        spacing = np.concatenate([np.linalg.norm(np.diff(r.states, axis=1), axis=-1).ravel()
                                  for r in recs])
        bad = np.mean(np.abs(spacing - rules.segment_length) > rules.spacing_tolerance
                      * rules.segment_length)
        err = np.concatenate([np.concatenate([r.diagnostics[f"{h}_target_error"] for h in
                                              ("left", "right")]) for r in recs])
        drift = np.concatenate([
            np.linalg.norm(r.diagnostics[f"{h}_settled_pos"] - r.diagnostics[f"{h}_release_pos"],
                           axis=-1) for r in recs for h in ("left", "right")])
        err, drift = err[np.isfinite(err)], drift[np.isfinite(drift)]
        settle = np.concatenate([r.diagnostics["settle_time"] for r in recs])
        timed = np.concatenate([r.diagnostics["settle_timed_out"] for r in recs])
        kink = np.array([bend_angles(r.states[1:]).max() for r in recs])
        # per-step displacement: mean |s_t+1 - s_t| over the segments, one value per transition
        disp = np.concatenate([np.linalg.norm(np.diff(r.states, axis=0), axis=-1).mean(-1)
                               for r in recs])
        rows.append((name, recipe.rope.bend_stiffness_per_joint, len(err), np.median(err) * 1e3,
                     err.max() * 1e3, np.median(drift) * 1e3, drift.max() * 1e3,
                     np.median(settle), settle.max(), timed.mean(), np.median(kink), kink.max(),
                     bad, disp.mean() * 1e3, np.percentile(disp, 90) * 1e3))
        print(name, rows[-1], flush=True)
    print(f"\n{'variant':<12} {'k N m/rad':>9} {'grasps':>6} {'err med':>8} {'err max':>8} "
          f"{'drift med':>9} {'drift max':>9} {'settle med':>10} {'settle max':>10} "
          f"{'timeouts':>8} {'kink med':>8} {'kink max':>8} {'>2% spacing':>11} "
          f"{'disp mean':>9} {'disp p90':>8}")
    for r in rows:
        print(f"{r[0][:40]:<12} {r[1]:>9.3g} {r[2]:>6d} {r[3]:>6.2f}mm {r[4]:>6.2f}mm "
              f"{r[5]:>7.2f}mm {r[6]:>7.2f}mm {r[7]:>9.2f}s {r[8]:>9.2f}s {r[9]:>8.0%} "
              f"{r[10]:>6.1f}deg {r[11]:>6.1f}deg {r[12]:>11.2%} {r[13]:>7.2f}mm {r[14]:>6.2f}mm")


if __name__ == "__main__":
    main()
