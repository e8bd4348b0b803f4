"""The store's boundary: it imports nothing above it, it alone writes dataset shards, and
`dlo_data.open_dataset` (above it) picks the block source for a folder or a URL."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

import dlo_data
from dlo_data import DatasetWriter
from dlo_data.store.reader import Dataset
from dlo_data.store.sources import LocalShards, RowGroupShards
from dlo_data.synthetic import random_episode

PKG = Path(dlo_data.__file__).parent
# What the store may build on: the error family, the record and rules types, the schema, the
# record checks, the action law (rules defaults), shipped resources, the package version.
BELOW_STORE = {"dlo_data", "dlo_data.errors", "dlo_data.records", "dlo_data.schema",
               "dlo_data.checks", "dlo_data.actions", "dlo_data.resources"}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module)
    return {m for m in out if m.startswith("dlo_data")}


def test_the_store_imports_nothing_above_it():
    upward = {f"{p.name} -> {m}" for p in (PKG / "store").glob("*.py") for m in _imports(p)
              if not m.startswith("dlo_data.store") and m not in BELOW_STORE}
    assert not upward, sorted(upward)
    for low in BELOW_STORE - {"dlo_data"}:  # and what it builds on does not reach back up
        path = PKG / (low.split(".", 1)[1] + ".py")
        assert all(m in BELOW_STORE for m in _imports(path)), (low, _imports(path))


def test_only_the_store_writes_dataset_shards():
    writer = re.compile(r"ParquetWriter\(|pq\.write_table\(|from mcap\.writer|"
                        r"write_parquet_shard\(|write_mcap_shard\(")
    outside = sorted(str(p.relative_to(PKG)) for p in PKG.rglob("*.py")
                     if p.parent.name != "store" and writer.search(p.read_text()))
    assert outside == []  # LeRobot's own files too: store/plain_parquet.py


def test_open_dataset_dispatches_paths_and_urls(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}, target_shard_bytes=40_000) as w:
        for e in range(6):
            w.add(random_episode(e, t=12))
    local = dlo_data.open_dataset(root)
    assert type(local) is Dataset and type(local.source) is LocalShards
    rows = dlo_data.open_dataset(root, fetch="row_group", max_groups=2)
    assert type(rows) is Dataset and type(rows.source) is RowGroupShards
    with pytest.raises(ValueError, match="fetch must be one of mirror, shard, row_group"):
        dlo_data.open_dataset(root, fetch="everything")  # type: ignore[arg-type]
    mirrored = dlo_data.open_dataset(root.as_uri(), cache_dir=tmp_path / "c1")
    assert type(mirrored) is Dataset and mirrored.root != root  # read from the verified cache
    lazy = dlo_data.open_dataset(root.as_uri(), cache_dir=tmp_path / "c2", fetch="row_group")
    assert type(lazy) is Dataset and type(lazy.source).__name__ == "RemoteShards"
    for ds in (rows, mirrored, lazy):
        assert ds.episode_ids.tolist() == local.episode_ids.tolist()
        for e in (0, 5):
            np.testing.assert_array_equal(ds.episode(e).states, local.episode(e).states)
            np.testing.assert_array_equal(ds.episode(e).delta, local.episode(e).delta)


def test_no_reader_overrides_the_store_readers_private_methods():
    """Remote and served datasets plug in a block source (`store/sources.py`) instead of
    subclassing `Dataset` and overriding the private method that finds an episode's block:
    no module but the reader defines or calls any of `Dataset`'s private methods."""
    private = {n for n in vars(Dataset) if n.startswith("_") and not n.startswith("__")}
    assert len(private) >= 2  # the episode lookup and the open-time file check
    found = sorted(
        f"{p.relative_to(PKG)}: {name}" for p in PKG.rglob("*.py")
        if p != PKG / "store" / "reader.py" for node in ast.walk(ast.parse(p.read_text()))
        for name in [getattr(node, "attr", None) if isinstance(node, ast.Attribute) else
                     node.name if isinstance(node, ast.FunctionDef) else None]
        if name in private)
    assert found == []
