"""Manifest edits `validate` must catch, and manifest shapes it must report without a crash.

Each edit keeps the manifest self-consistent enough to fool a reader (the shard files are
untouched, so every size and sha256 still matches): only comparing the manifest with what the
shards hold reveals it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DatasetCorruptError
from dlo_data.store.manifest_check import manifest_schema, structure_problems
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

REPO = Path(__file__).resolve().parents[1]
NEWTON_SHORT = Path(__file__).parent / "data" / "newton_short"


def _make(root: Path) -> Path:
    """9 episodes in 3 shards; ropes alternate "a"/"b" and sources "sim"/"real" so labels can
    be swapped."""
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(9):
            w.add(random_episode(e, t=5, seed=4, source=("sim", "real")[e % 2],
                                 rope_id=("a", "b")[e % 2]))
            if e % 3 == 2:
                w.commit()
    return root


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = _make(tmp_path_factory.mktemp("clean") / "ds")
    assert validate_dataset(root).ok, validate_dataset(root).violations
    return root


def _edited(clean: Path, tmp_path: Path, edit: Callable[[dict], None]) -> Path:
    root = tmp_path / "ds"
    import shutil

    shutil.copytree(clean, root)
    doc = json.loads((root / "manifest.json").read_text())
    edit(doc)
    (root / "manifest.json").write_text(json.dumps(doc))
    return root


def _lower_rows(d: dict) -> None:
    d["episodes"]["rows"][4] -= 1  # episode 4 silently loses its last transition


def _drop_episode(d: dict) -> None:
    i = d["episodes"]["id"].index(4)  # gone from the index, shard count adjusted to match
    for col in d["episodes"].values():
        del col[i]
    d["shards"][1]["episodes"] -= 1
    d["totals"]["episodes"] -= 1


def _swap(key: str) -> Callable[[dict], None]:
    def edit(d: dict) -> None:
        col = d["episodes"][key]
        col[3], col[4] = col[4], col[3]
    return edit


def _shard_transitions(d: dict) -> None:
    d["shards"][0]["transitions"] += 5


def _totals(d: dict) -> None:
    d["totals"]["transitions"] += 5


def _stats(d: dict) -> None:
    d["stats"]["fields"]["state"]["mean"][0] += 0.01


EDITS = {
    "row count lowered": (_lower_rows, "episode_index", 4, "5 rows"),
    "episode dropped from the index": (_drop_episode, "episode_index", 4, "missing from"),
    "source labels swapped": (_swap("source"), "episode_index", 3, "source"),
    "rope labels swapped": (_swap("rope_id"), "episode_index", 3, "rope_id"),
    "shard transition total": (_shard_transitions, "shard_totals", None, "transitions"),
    "totals block": (_totals, "manifest_totals", None, "totals.transitions"),
    "stats block": (_stats, "manifest_stats", None, "mean"),
}


@pytest.mark.parametrize("name", EDITS)
def test_validate_catches_manifest_edits(clean, tmp_path, name):
    edit, rule, episode, words = EDITS[name]
    root = _edited(clean, tmp_path, edit)
    report = validate_dataset(root)
    assert not report.ok
    hits = [v for v in report.errors if v.rule == rule]
    assert hits, [str(v) for v in report.errors]
    assert words in str(hits[0]), str(hits[0])
    if episode is not None:
        assert hits[0].episode == episode and hits[0].file == "data/shard-00001.parquet"


def test_a_reader_refuses_a_lowered_row_count(clean, tmp_path):
    edited = _edited(clean, tmp_path, _lower_rows)
    with pytest.raises(DatasetCorruptError, match="episode index places"):  # at open (footer)
        open_dataset(edited)
    ds = open_dataset(edited, verify="none")  # and without the open checks, at the read
    with pytest.raises(DatasetCorruptError, match="episode 4"):
        ds.episode(4)


def test_old_and_fresh_manifests_fit_the_schema(clean):
    for root in (clean, NEWTON_SHORT):
        doc = json.loads((root / "manifest.json").read_text())
        assert structure_problems(doc) == []
        assert validate_dataset(root).ok
    jsonschema = pytest.importorskip("jsonschema")
    for root in (clean, NEWTON_SHORT):  # the schema file is valid JSON Schema and agrees
        jsonschema.validate(json.loads((root / "manifest.json").read_text()), manifest_schema())


SHAPES = {
    "null": (None, "expected an object, got null"),
    "list": ([], "expected an object, got an array"),
    "episodes string": ("episodes", "$.episodes: expected an object, got a string"),
    "rules string": ("rules", "$.rules: expected an object, got a string"),
    "folder": ("folder", "is a folder, not a file"),
}


def _shape(clean: Path, tmp_path: Path, name: str) -> Path:
    value, _ = SHAPES[name]
    root = tmp_path / name.replace(" ", "_")
    import shutil

    shutil.copytree(clean, root)
    m = root / "manifest.json"
    if value == "folder":
        m.unlink()
        m.mkdir()
    elif isinstance(value, str):
        doc = json.loads(m.read_text())
        doc[value] = "abc"
        m.write_text(json.dumps(doc))
    else:
        m.write_text(json.dumps(value))
    return root


def test_bad_manifest_shapes_give_one_line_never_a_traceback(clean, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for name, (_, words) in SHAPES.items():
        root = _shape(clean, tmp_path, name)
        report = validate_dataset(root)
        assert [v.rule for v in report.violations] == ["manifest"], name
        assert words in report.violations[0].message, (name, report.violations[0].message)
        with pytest.raises(DatasetCorruptError, match="manifest"):
            open_dataset(root)
        with pytest.raises(DatasetCorruptError):
            DatasetWriter(root, resume=True)
        res = subprocess.run([sys.executable, "-m", "dlo_data.cli", "validate", str(root)],
                             capture_output=True, text=True, env=env)
        assert res.returncode == 1 and "Traceback" not in res.stderr + res.stdout, res.stderr
        lines = res.stdout.strip().splitlines()
        assert len(lines) == 2 and words in lines[0] and "FAILED" in lines[1], lines
