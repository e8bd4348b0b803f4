"""Recipe hashes and the recorded recipe JSON may not change silently.

The values below were computed on `main` before the shape law's two classes (`ShapeLaw` for
the sampler, `ShapeSpec` for the recipe's [initial_shape] table) became one type: a refactor of
the recipe's types must leave every shipped recipe's hash, and the JSON a manifest records,
byte-identical, or old datasets would stop matching their recipe (`release build` looks
recipes up by hash; `verify --resimulate` rebuilds the physics from the recorded JSON).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from dlo_data.resources import resource_dir
from dlo_data.sim.recipe import load_recipe, recipe_from_dict, recipe_sha256

DATA = Path(__file__).parent / "data"

# name: (Recipe.sha256(), sha256 of json.dumps(Recipe.to_dict()) in field order, as on disk)
PINNED = {
    "quick": ("b1c2a55e03d1951230f3bea4c9afe390f51e4c94fa5174e4acccbc9267275bea",
              "ad57ce553c6710f32931e9ede0dfe17fb26b554dc0ecc740c23a5e7308398320"),
    "forwarddlo": ("96338ee8e6c008cfd4cb137822ccdd516ac2b3ec85a9c8e77bc73b61ba6b01c8",
                   "a6468d5d5e98c91e88c7b3010833629f8bb497f0898a832e8e18ec9cede5ba76"),
}
# tests/data/newton_short (an old dataset): its recorded recipe rebuilt through recipe_from_dict
NEWTON_SHORT = ("e7456a4a274ed24562a117cd7f841e2bd125190c29069787d662c36887f27ab4",
                "7ea11e28092601ca5b155d2e52c11bc8c564ce68992f08f04b3e88ff38ff812b",
                "24ab2ac4df899366c88c2b25cb68eabd9b93e7b8b107b333ed93a1b21b6a74b1")


def _on_disk(d: dict) -> str:
    return hashlib.sha256(json.dumps(d).encode()).hexdigest()


def test_every_shipped_recipe_is_pinned():
    shipped = sorted(p.stem for p in resource_dir("generators").glob("*.toml"))
    assert shipped == sorted(PINNED), "a new shipped recipe needs its hashes pinned here"


@pytest.mark.parametrize("name", sorted(PINNED))
def test_shipped_recipe_hashes_are_unchanged(name):
    r = load_recipe(name)
    assert (r.sha256(), _on_disk(r.to_dict())) == PINNED[name]


def test_old_dataset_recipe_round_trips_to_the_same_hashes():
    src = json.loads((DATA / "newton_short" / "manifest.json").read_text())["source"]
    r = recipe_from_dict(src["recipe"], "newton_short")
    assert (r.sha256(), _on_disk(r.to_dict()), recipe_sha256(src["recipe"])) == NEWTON_SHORT
    assert r.to_dict()["shape"] == src["recipe"]["shape"]  # the [initial_shape] JSON, as recorded
