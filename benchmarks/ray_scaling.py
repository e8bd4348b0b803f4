"""Ray scaling of CPU generation: 1 vs 2 (or more) Ray workers on this machine.

Anchor: the same episodes in one process without Ray, measured in the same run. Kernel
compilation is excluded by a warm-up run first (the Warp cache is shared by all workers).
Usage: python benchmarks/ray_scaling.py [--recipe quick] [--episodes 4] [--workers 1 2]
       [--device cpu --worlds 1]   (on a GPU host: --device cuda --workers 1 for one GPU actor)
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def _single(recipe_name: str, episodes: int, worlds: int, device: str) -> float:
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes
    from dlo_data.sim.recipe import load_recipe

    recipe = load_recipe(recipe_name)
    t0 = time.perf_counter()
    runner = BatchRunner(recipe, worlds, device)
    n = sum(r.n_transitions for r in run_episodes(recipe, 0, range(episodes), runner))
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--recipe", default="quick")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--worlds", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    import ray

    from dlo_data.distributed.ray_generate import generate_on_ray

    _single(args.recipe, 1, 1, args.device)  # warm-up: compile kernels once
    base = _single(args.recipe, args.episodes, args.worlds, args.device)
    rows = [("single process (anchor)", 1, base)]
    for n in args.workers:
        ray.init(num_cpus=max(n, 1), include_dashboard=False, log_to_driver=False)
        out = Path(tempfile.mkdtemp()) / "ds"
        s = generate_on_ray(args.recipe, str(out), episodes=args.episodes, worlds=args.worlds,
                            device=args.device, actors=n, unit_size=1, progress=False)
        rows.append((f"ray, {n} worker(s)", n, s.transitions_per_s))
        ray.shutdown()
        shutil.rmtree(out.parent, ignore_errors=True)
    print(f"\n{args.recipe}: {args.episodes} episodes, device {args.device}, W={args.worlds}")
    print(f"{'run':<26}{'workers':>8}{'transitions/s':>15}{'vs anchor':>11}{'per worker':>12}")
    for name, n, rate in rows:
        print(f"{name:<26}{n:>8}{rate:>15.3f}{rate / base:>11.2f}{rate / n:>12.3f}")
    print("Ray rates include actor start-up and Newton model build per worker.")


if __name__ == "__main__":
    main()
