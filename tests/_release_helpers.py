"""Shared by the release tests: a synthetic sim input that carries the `quick` recipe."""

from __future__ import annotations

from pathlib import Path

from dlo_data.sim.recipe import load_recipe
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode


def write_sim_input(root: Path, n: int, t: int, seed: int = 7) -> Path:
    """n synthetic episodes of t transitions, recorded as a `quick`-recipe generation run."""
    recipe = load_recipe("quick")
    source = {"kind": "sim", "recipe_name": "quick", "recipe": recipe.to_dict(), "seed": seed}
    with DatasetWriter(root, producer={"stage": "generate"}, source=source,
                       rules=recipe.rules()) as w:
        for e in range(n):
            w.add(random_episode(e, t, seed=seed, rope_id="sim"))
    return root
