"""Typed manifest provenance: each producer's `source` block read as its dataclass, the JSON on
disk unchanged, and a field of the wrong type reported as one line naming manifest and field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DatasetCorruptError
from dlo_data.records import ActionRules
from dlo_data.store.manifest import Manifest, load_manifest
from dlo_data.store.provenance import (
    OtherSource,
    Producer,
    RealSource,
    ReleaseSource,
    SimSource,
)
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

NEWTON_SHORT = Path(__file__).parent / "data" / "newton_short"


def test_an_old_generated_dataset_opens_with_typed_provenance():
    m = open_dataset(NEWTON_SHORT).manifest
    p = m.provenance
    assert isinstance(p, SimSource)
    assert p.recipe_name == "forwarddlo-short" and p.seed == 0
    assert p.recipe_sha256 is None  # written before the hash was recorded: still opens
    assert p.recipe["rope"]["segments"] == 70
    assert m.recipe_or_kind == "forwarddlo-short"
    assert m.action_rules == ActionRules.from_dict(m.rules)
    doc = json.loads((NEWTON_SHORT / "manifest.json").read_text())
    assert Manifest.from_dict(doc).to_dict() == doc  # same JSON back, key order included
    assert list(Manifest.from_dict(doc).to_dict()["source"]) == list(doc["source"])


def _write(root: Path, source: dict) -> Path:
    with DatasetWriter(root, source=source) as w:
        w.add(random_episode(0, t=4))
    return root


def test_ingest_and_other_sources_are_typed(tmp_path):
    real = _write(tmp_path / "real", {"kind": "real", "format": "tuples", "src": "/rig",
                                      "perception": None, "rope": {"segments": 70}})
    p = load_manifest(real).provenance
    assert isinstance(p, RealSource) and p.format == "tuples" and p.rope == {"segments": 70}
    other = load_manifest(_write(tmp_path / "other", {"kind": "test"})).provenance
    assert isinstance(other, OtherSource) and other.kind == "test"


def test_a_release_block_is_typed(tmp_path):
    from dlo_data.release.block import release_info
    from dlo_data.release.build import ReleaseOptions, build_release

    src = _write(tmp_path / "sim", {"kind": "sim", "recipe_name": "synthetic", "seed": 3})
    m = build_release([src], tmp_path / "rel", ReleaseOptions(figures=False, mcap=False))
    p = load_manifest(tmp_path / "rel").provenance
    assert isinstance(p, ReleaseSource) and p.release is not None
    info = release_info(m)
    assert info.configs == ["sim"] and info.name == p.name == "dlo-rope-dynamics"
    assert info.inputs[0]["name"] == "sim" and info.inputs[0]["seed"] == 3
    assert sum(s["episodes"] for s in info.splits["sim"].values()) == 1


def _edited_field_is_one_clear_line(root, block: str, field: str, value, where: str) -> None:
    """Set manifest[block][field] = value: opening says so in one line naming the manifest,
    and validate reports it."""
    doc = json.loads((root / "manifest.json").read_text())
    doc[block][field] = value
    (root / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetCorruptError, match=where) as err:
        open_dataset(root)
    assert str(root / "manifest.json") in str(err.value) and "\n" not in str(err.value)
    report = validate_dataset(root)
    assert not report.ok and any(where in v.message for v in report.errors)


@pytest.mark.parametrize("field, value, where", [
    ("seed", "zero", "source.seed must be an integer"),
    ("recipe", [1, 2], "source.recipe must be an object"),
    ("kind", 7, "source.kind must be a string"),
])
def test_a_provenance_field_of_the_wrong_type_is_one_clear_line(tmp_path, field, value, where):
    root = _write(tmp_path / "ds", {"kind": "sim", "recipe_name": "synthetic", "seed": 0})
    _edited_field_is_one_clear_line(root, "source", field, value, where)


def test_the_producer_block_is_typed_and_written_back_unchanged(tmp_path):
    m = open_dataset(NEWTON_SHORT).manifest
    p = m.producer_info
    assert isinstance(p, Producer)
    assert (p.tool, p.version, p.command, p.device, p.worlds) == ("dlo-data", "0.1.0",
                                                                 "generate", "cpu", 8)
    assert (p.newton, p.warp, p.stage) == ("1.8.0", "1.19.0", None)
    doc = json.loads((NEWTON_SHORT / "manifest.json").read_text())
    assert list(Manifest.from_dict(doc).to_dict()["producer"]) == list(doc["producer"])
    new = load_manifest(_write(tmp_path / "ds", {"kind": "test"})).producer_info
    assert new.tool == "dlo-data" and new.device is None  # a writer records tool and version


@pytest.mark.parametrize("field, value, where", [
    ("worlds", "eight", "producer.worlds must be an integer"),
    ("device", 0, "producer.device must be a string"),
    ("version", [0, 1], "producer.version must be a string"),
])
def test_a_producer_field_of_the_wrong_type_is_one_clear_line(tmp_path, field, value, where):
    root = _write(tmp_path / "ds", {"kind": "test"})
    _edited_field_is_one_clear_line(root, "producer", field, value, where)
