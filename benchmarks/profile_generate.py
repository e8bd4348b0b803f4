"""Where a generation frame spends its GPU time: per-kernel totals over a few frames.

    python benchmarks/profile_generate.py --device cuda:0 --worlds 2048 --frames 5
"""

from __future__ import annotations

import argparse
import itertools
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--worlds", type=int, default=2048)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--recipe", default="forwarddlo")
    a = ap.parse_args()
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.episodes import episode_load, plan_episode
    from dlo_data.sim.recipe import load_recipe

    recipe = load_recipe(a.recipe)
    runner = BatchRunner(recipe, a.worlds, a.device, use_graph=False)
    loads = [episode_load(recipe, *plan_episode(recipe, 0, e)) for e in range(a.worlds)]
    runner.load(list(range(a.worlds)), loads)
    runner.run_frames(60)  # past the initial settle, into manipulation
    wp.synchronize()
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    runner.run_frames(a.frames)
    wp.synchronize()
    results = wp.timing_end()
    tot: dict[str, float] = defaultdict(float)
    cnt: dict[str, int] = defaultdict(int)
    for r in results:
        tot[r.name] += r.elapsed
        cnt[r.name] += 1
    total = sum(tot.values())
    subs = a.frames * recipe.solver.substeps
    print(f"{a.worlds} worlds, {a.frames} frames: {total / subs:.3f} ms kernel time per substep, "
          f"{sum(cnt.values()) / subs:.0f} launches per substep")
    for name, t in itertools.islice(sorted(tot.items(), key=lambda kv: -kv[1]), 18):
        print(f"  {100 * t / total:5.1f} %  {t / subs:7.3f} ms/substep  x{cnt[name] / subs:4.0f}  "
              f"{name[:90]}")


if __name__ == "__main__":
    main()
