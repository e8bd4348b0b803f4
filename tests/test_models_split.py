"""The trainer's train/validation split follows a release's splits, never mixing test into train."""

from __future__ import annotations

import json
from pathlib import Path

from dlo_data.models.train import split_episodes
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode


def _dataset(root: Path, n: int) -> Path:
    with DatasetWriter(root, source={"kind": "sim", "recipe_name": "synthetic", "seed": 0}) as w:
        for e in range(n):
            w.add(random_episode(e, t=4))
    return root


def test_release_splits_are_used(tmp_path):
    root = _dataset(tmp_path / "rel", 6)
    m = json.loads((root / "manifest.json").read_text())
    m["source"]["release"] = {"splits": {"default": {"train": {"episode_ids": [0, 1, 2, 3]},
                                                     "test": {"episode_ids": [4, 5]}}}}
    (root / "manifest.json").write_text(json.dumps(m))
    train, val = split_episodes(root, 0.5, seed=0)
    assert sorted(train) == [0, 1, 2, 3]
    assert sorted(val) == [4, 5]


def test_without_splits_a_seeded_hold_out(tmp_path):
    root = _dataset(tmp_path / "plain", 6)
    train, val = split_episodes(root, 0.34, seed=0)
    assert sorted(train + val) == list(range(6)) and val and not set(train) & set(val)
    assert split_episodes(root, 0.34, seed=0) == (train, val)
