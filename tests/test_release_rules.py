"""A release of inputs with different rules (rope geometry, action law) keeps each input's rules;
a release that fails its own check leaves nothing and says why in a summary."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dlo_data.records import ActionRules
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.verify import ReleaseCheckError, verify_release
from dlo_data.sim.recipe import load_recipe
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode

LONG = 0.015  # a real rope of 15 mm segments next to the 10 mm sim rope


def _sim(root: Path, n: int = 12) -> Path:
    recipe = load_recipe("quick")
    source = {"kind": "sim", "recipe_name": "quick", "recipe": recipe.to_dict(), "seed": 7}
    with DatasetWriter(root, source=source, rules=recipe.rules(), write_mcap=False) as w:
        for e in range(n):
            w.add(random_episode(e, 3, seed=7, rope_id="sim"))
    return root


def _long_real(root: Path, n: int = 6) -> Path:
    """Real episodes of a rope with 15 mm segments, held to that rope's own rules."""
    rules = ActionRules.permissive()
    rules.segment_length, rules.spacing_tolerance = LONG, 0.1
    with DatasetWriter(root, source={"kind": "real", "format": "tuples"}, rules=rules,
                       write_mcap=False) as w:
        for e in range(n):
            rec = random_episode(e, 3, seed=5, source="real", rope_id="long")
            rec.states = rec.states * np.float32(LONG / 0.01)
            w.add(rec)
    return root


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("rules")
    return _sim(base / "sim"), _long_real(base / "long")


def test_mixed_rules_release_verifies_and_keeps_each_inputs_rules(
    inputs: tuple[Path, Path], tmp_path: Path
) -> None:
    sim, long = inputs
    rel = tmp_path / "REL"
    m = build_release([sim, long], rel, ReleaseOptions(figures=False, mcap=False))
    report = verify_release(rel, check_mcap=False)
    assert report.ok, report.summary()
    r = subprocess.run([sys.executable, "-m", "dlo_data.cli", "validate", str(rel)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    block = m.source["release"]
    by_input = {i["name"]: ActionRules.from_dict(i["rules"])
                for i in block["provenance"]["inputs"]}
    assert by_input["sim"].segment_length == 0.01 and by_input["long"].segment_length == LONG
    hull = ActionRules.from_dict(m.rules)  # the manifest's one block holds both bands
    lo, hi = hull.segment_length * (1 - hull.spacing_tolerance), hull.segment_length * (
        1 + hull.spacing_tolerance)
    assert lo <= 0.01 * 0.98 and hi >= LONG * 1.1
    # each episode is still held to its own input's rules: a sim rope of 15 mm would not pass
    strict = tmp_path / "strict"
    shutil.copytree(rel, strict)
    doc = json.loads((strict / "manifest.json").read_text())
    for i in doc["source"]["release"]["provenance"]["inputs"]:
        if i["name"] == "long":
            i["rules"]["segment_length"] = 0.01
    (strict / "manifest.json").write_text(json.dumps(doc))
    check = verify_release(strict, check_mcap=False)
    # every state of the 6 long-rope episodes, and the edited manifest's checksum
    assert check.counts() == {"spacing": 6 * 4, "checksums": 1}
    assert all("rules of input 'long'" in e for e in check.errors if "[spacing]" in e)


def test_failed_release_leaves_nothing_and_summarises(inputs: tuple[Path, Path],
                                                      tmp_path: Path) -> None:
    sim, long = inputs
    bad = tmp_path / "bad"
    shutil.copytree(long, bad)
    doc = json.loads((bad / "manifest.json").read_text())
    doc["rules"]["segment_length"] = 0.01  # the manifest now lies about its rope
    (bad / "manifest.json").write_text(json.dumps(doc))
    out = tmp_path / "out" / "REL"
    with pytest.raises(ReleaseCheckError) as info:
        build_release([sim, bad], out, ReleaseOptions(figures=False, mcap=False))
    assert info.value.report.counts()["spacing"] >= 6
    assert not (tmp_path / "out").exists()  # not even the parent it made
    r = subprocess.run([sys.executable, "-m", "dlo_data.cli", "release", str(sim), str(bad),
                        "--out", str(out), "--no-figures", "--no-mcap"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert "failed its own check, nothing was written" in lines[0]
    assert "spacing" in lines[0] and "error(s)" in lines[0]
    assert len(lines) <= 5, r.stderr  # a summary and a few examples, not every violation
    assert not (tmp_path / "out").exists()  # not even the parent it made


def test_validate_holds_each_episode_to_its_own_inputs_rules(
    inputs: tuple[Path, Path], tmp_path: Path
) -> None:
    """`dlo-data validate REL` checks an episode against its own input's rules, not only their
    hull: a sim rope held to the real rope's 15 mm spacing band would pass the hull."""
    from dlo_data.validate import validate_dataset

    sim, long = inputs
    rel = tmp_path / "REL"
    build_release([sim, long], rel, ReleaseOptions(figures=False, mcap=False))
    assert validate_dataset(rel, check_mcap=False).ok
    doc = json.loads((rel / "manifest.json").read_text())
    for inp in doc["source"]["release"]["provenance"]["inputs"]:
        if inp["kind"] == "sim":  # as if the sim input's rope had been 15 mm
            inp["rules"]["segment_length"] = LONG
    (rel / "manifest.json").write_text(json.dumps(doc))
    report = validate_dataset(rel, check_mcap=False)
    assert not report.ok
    bad = {v.rule for v in report.errors}
    assert "spacing" in bad, bad
    sim_ids = {e for e, src in zip(doc["episodes"]["id"], doc["episodes"]["source"])
               if src == "sim"}
    assert {v.episode for v in report.errors if v.rule == "spacing"} <= sim_ids
