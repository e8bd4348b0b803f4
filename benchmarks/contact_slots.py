"""How many rigid contact slots a rope really uses, against the capacity the recipe reserves.

The recipe reserves `solver.contacts_per_world` slots per world in Newton's CollisionPipeline and
SolverVBD keeps a per-body list of `rigid_body_contact_buffer_size` (64) contacts. Every slot costs
memory and, in `update_duals_body_body_contacts` and the collision kernels, a thread per
substep. This runs the generation loop (real episodes: settle, grasp, lift, move, place) and reads,
after each collision pass, the contacts per world and per body: max, p99 and mean.

    python benchmarks/contact_slots.py --device cpu --worlds 8 --frames 300
    python benchmarks/contact_slots.py --device cuda:0 --worlds 2048 --frames 600
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def per_world_counts(runner) -> tuple:
    """(contacts per world, contacts per body) in the current contact set, as numpy arrays."""
    import numpy as np

    wld = runner.world
    c = wld.contacts
    count = int(c.rigid_contact_count.numpy()[0])
    shape_body = wld.model.shape_body.numpy()
    s0 = c.rigid_contact_shape0.numpy()[:count]
    s1 = c.rigid_contact_shape1.numpy()[:count]
    b0 = np.where(s0 >= 0, shape_body[np.maximum(s0, 0)], -1)
    b1 = np.where(s1 >= 0, shape_body[np.maximum(s1, 0)], -1)
    body = np.where(b0 >= 0, b0, b1)  # every contact touches at least one rope body
    n = runner.n
    worlds = np.bincount(body[body >= 0] // n, minlength=runner.n_worlds)
    bodies = np.bincount(b0[b0 >= 0], minlength=wld.model.body_count)
    bodies += np.bincount(b1[b1 >= 0], minlength=wld.model.body_count)
    return worlds, bodies, count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--worlds", type=int, default=8)
    ap.add_argument("--frames", type=int, default=300, help="frames to sample (1/60 s each)")
    ap.add_argument("--every", type=int, default=5, help="sample every N frames")
    ap.add_argument("--recipe", default="forwarddlo")
    a = ap.parse_args()
    from dlo_data.sim.generate import warp_setup

    warp_setup()
    import numpy as np

    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes
    from dlo_data.sim.recipe import load_recipe

    recipe = load_recipe(a.recipe)
    runner = BatchRunner(recipe, a.worlds, a.device)
    per_world: list[np.ndarray] = []
    per_body: list[np.ndarray] = []
    totals: list[int] = []
    frames = 0

    def on_frames(n: int) -> None:
        nonlocal frames
        frames += n
        w, b, t = per_world_counts(runner)
        per_world.append(w)
        per_body.append(b)
        totals.append(t)

    def stop() -> bool:
        return frames >= a.frames

    for _ in run_episodes(recipe, 0, itertools.count(), runner, poll_frames=a.every,
                          on_frames=on_frames, stop=stop):
        pass
    w = np.concatenate(per_world)
    b = np.concatenate(per_body)
    cap = recipe.solver.contacts_per_world
    print(f"{a.worlds} worlds on {a.device}, {frames} frames, {len(totals)} samples "
          f"(recipe {recipe.name}, capacity {cap} slots per world, 64 per body)")
    print(f"  contacts per world: max {w.max()}, p99 {np.percentile(w, 99):.0f}, "
          f"mean {w.mean():.1f}  ({100 * w.max() / cap:.1f} % of capacity at most)")
    print(f"  contacts per body:  max {b.max()}, p99 {np.percentile(b, 99):.0f}, "
          f"mean {b.mean():.2f}")
    print(f"  all worlds: max {max(totals)} of {cap * a.worlds} slots")


if __name__ == "__main__":
    main()
