"""Shared by the serve/remote tests: a small served folder with two datasets."""

from __future__ import annotations

from pathlib import Path

from dlo_data import DatasetWriter
from dlo_data.synthetic import random_episode


def write_dataset(root: Path, n: int = 12, t: int = 20, *, shard_bytes: int = 120_000) -> Path:
    """n episodes alternating sources (sim/real) and ropes (blue/white), several shards."""
    with DatasetWriter(root, source={"kind": "test"}, target_shard_bytes=shard_bytes) as w:
        for e in range(n):
            w.add(random_episode(e, t=t, seed=3, source="sim" if e % 2 else "real",
                                 rope_id="blue" if e % 3 else "white"))
    return root


def served_folder(tmp: Path) -> Path:
    """tmp/lab/{quick, real/part1}: two datasets under one served folder."""
    lab = tmp / "lab"
    write_dataset(lab / "quick")
    write_dataset(lab / "real" / "part1", n=5, t=8)
    return lab
