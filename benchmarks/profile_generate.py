"""Where a generation frame spends its time: per-kernel totals over a few frames.

On CUDA the kernel times come from Warp's CUDA timing; on CPU, where launches are synchronous,
from timing each launch (ours and Newton's) on the host.

    python benchmarks/profile_generate.py --device cuda:0 --worlds 2048 --frames 5
    python benchmarks/profile_generate.py --device cpu --worlds 64 --frames 2
    python benchmarks/profile_generate.py --device cuda:0 --set solver.path=fused
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@contextlib.contextmanager
def host_timed_launches(tot: dict[str, float], cnt: dict[str, int]):
    """Time every wp.launch on the host (ms), in our kernels and in Newton's VBD solver."""
    import warp as wp

    originals = {"launch": wp.launch, "launch_tiled": wp.launch_tiled}

    def timed(original):
        def run(kernel, *args, **kwargs):
            t0 = time.perf_counter()
            out = original(kernel, *args, **kwargs)
            name = getattr(kernel, "key", str(kernel))
            tot[name] += 1e3 * (time.perf_counter() - t0)
            cnt[name] += 1
            return out

        return run

    for name, original in originals.items():  # Newton calls them through the module too
        setattr(wp, name, timed(original))
    try:
        yield
    finally:
        for name, original in originals.items():
            setattr(wp, name, original)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--worlds", type=int, default=2048)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--recipe", default="forwarddlo")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a recipe value, e.g. --set solver.path=fused")
    a = ap.parse_args()
    from dlo_data.sim.generate import warp_setup

    wp = warp_setup()  # our kernel cache, no banner
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.episodes import episode_load, plan_episode
    from dlo_data.sim.recipe import load_recipe, with_overrides

    recipe = with_overrides(load_recipe(a.recipe), a.set)
    runner = BatchRunner(recipe, a.worlds, a.device, use_graph=False)
    loads = [episode_load(recipe, *plan_episode(recipe, 0, e)) for e in range(a.worlds)]
    runner.load(list(range(a.worlds)), loads)
    runner.run_frames(60)  # past the initial settle, into manipulation
    wp.synchronize()
    tot: dict[str, float] = defaultdict(float)
    cnt: dict[str, int] = defaultdict(int)
    if wp.get_device(a.device).is_cuda:
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        runner.run_frames(a.frames)
        wp.synchronize()
        for r in wp.timing_end():
            tot[r.name] += r.elapsed
            cnt[r.name] += 1
    else:
        with host_timed_launches(tot, cnt):
            runner.run_frames(a.frames)
    total = sum(tot.values())
    subs = a.frames * recipe.solver.substeps
    print(f"{a.worlds} worlds, {a.frames} frames, solver path {recipe.solver.path}: "
          f"{total / subs:.3f} ms kernel time per substep, "
          f"{sum(cnt.values()) / subs:.0f} launches per substep")
    for name, t in itertools.islice(sorted(tot.items(), key=lambda kv: -kv[1]), 18):
        print(f"  {100 * t / total:5.1f} %  {t / subs:7.3f} ms/substep  x{cnt[name] / subs:4.0f}  "
              f"{name[:90]}")


if __name__ == "__main__":
    main()
