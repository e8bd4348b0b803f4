"""Simulation: Newton VBD rope episodes from a recipe and a seed (`dlo-data generate`).

Public API (names resolve lazily: importing this package loads neither Newton nor Warp; they
load when a run starts, and a missing one raises MissingDependencyError)::

    load_recipe(name_or_path) -> Recipe          # generators/<name>.toml or a path
    with_overrides(recipe, ["solver.path=fused", ...]) -> Recipe   # checked like a file
    recipe_from_dict(manifest_recipe, where) -> Recipe            # what a manifest recorded
    Recipe(...).rules() / .to_dict() / .sha256()
    generate_dataset(recipe, out, episodes=, seed=, device=, worlds=, resume=) -> GenerateSummary
    resimulate(path, k, device=, worlds=, pick_seed=, tolerance_m=) -> ResimulationReport

Stages: recipe.py (settings) -> episodes.py (seeded shapes and actions per episode and attempt)
-> world.py / batch.py (W worlds in one Newton model, CUDA-graph frames; fused.py: the fused
world-per-block solver path) -> driver.py (keeps worlds busy, regenerates failed episodes) ->
episode records -> the store (generate.py wires them to the writer). resimulate.py re-runs
stored episodes from a manifest alone.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

_WHERE = {
    "Recipe": "recipe", "load_recipe": "recipe", "with_overrides": "recipe",
    "recipe_from_dict": "recipe", "generate_dataset": "generate", "GenerateSummary": "generate",
    "resimulate": "resimulate", "ResimulationReport": "resimulate",
}
__all__ = ["GenerateSummary", "Recipe", "ResimulationReport", "generate_dataset",
           "load_recipe", "recipe_from_dict", "resimulate", "with_overrides"]

if TYPE_CHECKING:  # pragma: no cover
    from dlo_data.sim.generate import GenerateSummary, generate_dataset
    from dlo_data.sim.recipe import Recipe, load_recipe, recipe_from_dict, with_overrides
    from dlo_data.sim.resimulate import ResimulationReport, resimulate


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(import_module(f"dlo_data.sim.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'dlo_data.sim' has no attribute {name!r}")
