"""`dlo-data verify --resimulate K`: a stored dataset is what its recorded recipe and seeds make.

A user's story: download a generated dataset, re-run a few random episodes from its manifest
alone and see them come out bit-identical on the device that made them; edit the recorded physics
(as a producer who changed the rope but kept the old recipe in the manifest would) and see the
check fail with the episode named.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dlo_data.cli import app
from dlo_data.errors import DloDataError, RecipeError
from dlo_data.sim.recipe import load_recipe, recipe_from_dict
from dlo_data.sim.resimulate import pick_episodes

DATA = Path(__file__).parent / "data" / "newton_short"
runner = CliRunner()


# -- fast: the recorded recipe, the draw, the arguments --------------------------------------
@pytest.mark.parametrize("name", ["forwarddlo", "quick"])
def test_recorded_recipe_rebuilds_the_same_physics(name):
    recipe = load_recipe(name)
    again = recipe_from_dict(json.loads(json.dumps(recipe.to_dict())), "manifest.json")
    assert again.sha256() == recipe.sha256()
    assert again.solver == recipe.solver and again.rope == recipe.rope


def test_recorded_recipe_with_an_unknown_setting_is_refused():
    doc = load_recipe("quick").to_dict()
    doc["rope"]["twist_stiffness"] = 1.0
    with pytest.raises(RecipeError, match="twist_stiffness"):
        recipe_from_dict(doc, "manifest.json")
    doc = load_recipe("quick").to_dict()
    doc["magnets"] = {}
    with pytest.raises(RecipeError, match="magnets"):
        recipe_from_dict(doc, "manifest.json")


def test_the_episode_draw_is_seeded_and_distinct():
    ids = np.arange(40)
    a, b = pick_episodes(ids, 5, 7), pick_episodes(ids, 5, 7)
    assert a == b and len(set(a)) == 5 and set(a) <= set(range(40))
    assert pick_episodes(ids, 100, 0) == list(range(40))
    with pytest.raises(DloDataError):
        pick_episodes(ids, 0, 0)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dlo_data.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_bad_device_is_refused_before_anything_runs():
    res = _cli("verify", str(DATA), "--resimulate", "1", "--device", "banana")
    assert res.returncode == 2, res.stderr
    assert "--device" in res.stderr and "Traceback" not in res.stderr


def test_data_that_was_not_generated_cannot_be_resimulated(tmp_path):
    from dlo_data import DatasetWriter
    from dlo_data.synthetic import random_episode

    real = tmp_path / "real"
    with DatasetWriter(real, source={"kind": "real"}) as w:
        for e in range(2):
            w.add(random_episode(e, t=4, source="real"))
    res = _cli("verify", str(real), "--resimulate", "1")
    assert res.returncode == 2, res.stdout + res.stderr
    assert "generated dataset" in res.stderr and "Traceback" not in res.stderr


# -- slow: real Newton physics on CPU --------------------------------------------------------
@pytest.mark.slow
def test_a_release_resimulates_bit_identical_on_the_same_device(tmp_path):
    """Through a release: episodes renumbered, rows re-encoded, the sub-seeds carried along."""
    pytest.importorskip("newton")
    rel = tmp_path / "rel"
    made = runner.invoke(app, ["release", str(DATA), "--out", str(rel), "--no-mcap",
                               "--no-figures"])
    assert made.exit_code == 0, made.output
    res = runner.invoke(app, ["verify", str(rel), "--resimulate", "2", "--worlds", "2"])
    assert res.exit_code == 0, res.output
    assert "2 bit-identical" in res.output and "largest state difference 0.0000 mm" in res.output
    assert "same device as recorded" in res.output and ": OK (" in res.output


@pytest.mark.slow
def test_edited_recorded_physics_fails_the_check(tmp_path):
    pytest.importorskip("newton")
    from dlo_data.sim.resimulate import resimulate

    copy = tmp_path / "edited"
    shutil.copytree(DATA, copy)
    doc = json.loads((copy / "manifest.json").read_text())
    doc["source"]["recipe"]["rope"]["friction"] = 0.2  # stored episodes were made with 0.8
    (copy / "manifest.json").write_text(json.dumps(doc))
    report = resimulate(copy, 1, pick_seed=3)
    (ep,) = report.episodes
    assert not report.ok and ep.actions_equal  # same seeds, same actions; other physics
    assert ep.max_abs_diff_m > report.tolerance_m


def test_the_sim_facade_loads_no_physics_until_a_run():
    """`dlo_data.sim` names its API lazily: a recipe can be read without Newton or Warp."""
    code = ("import sys, dlo_data.sim as s; r = s.load_recipe('quick'); s.resimulate; "
            "s.generate_dataset; assert r.name == 'quick'; "
            "assert 'warp' not in sys.modules and 'newton' not in sys.modules, 'heavy import'")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
