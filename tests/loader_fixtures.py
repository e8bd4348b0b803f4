"""Small valid datasets for the loader and stats tests (and the loader benchmark).

States are random planar ropes: 70 centres exactly 0.01 m apart along a random walk of the
heading, resting at z = radius (a zero-variance dimension, on purpose). Actions follow the
paper's law (40/40/20, |delta| in [5, 30] mm, bimanual grasps >= 10 apart).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dlo_data.records import EpisodeRecord
from dlo_data.store.writer import DatasetWriter

N = 70


def random_ropes(rng: np.random.Generator, count: int, z: float = 0.005) -> np.ndarray:
    """(count, 70, 3) float32 ropes with 0.01 m spacing, on the table."""
    heading = rng.uniform(0, 2 * np.pi, (count, 1)) + np.cumsum(
        rng.normal(0, 0.15, (count, N - 1)), axis=1)
    steps = 0.01 * np.stack([np.cos(heading), np.sin(heading)], -1)
    xy = np.concatenate([np.zeros((count, 1, 2)), np.cumsum(steps, axis=1)], axis=1)
    xy += rng.uniform(-0.2, 0.2, (count, 1, 2)) - xy.mean(axis=1, keepdims=True)
    return np.concatenate([xy, np.full((count, N, 1), z)], -1).astype(np.float32)


def random_actions(rng: np.random.Generator, t: int) -> tuple[np.ndarray, ...]:
    u = rng.random(t)
    mode = np.where(u < 0.4, 0, np.where(u < 0.8, 1, 2))
    active = np.stack([mode != 1, mode != 0], 1)
    index = rng.integers(0, N, (t, 2))
    left = rng.integers(0, N - 10, t)
    index[mode == 2, 0] = left[mode == 2]
    index[mode == 2, 1] = left[mode == 2] + 10 + rng.integers(0, N - 10 - left[mode == 2])
    theta = rng.uniform(0, 2 * np.pi, (t, 2))
    mag = rng.uniform(0.005, 0.030, (t, 2))
    delta = np.stack([mag * np.cos(theta), mag * np.sin(theta)], -1)
    return active, index, delta


def make_records(n_episodes: int, lengths: int | Sequence[int], *, seed: int = 0,
                 first_id: int = 0, source: str = "sim", rope_id: str = "sim",
                 recipe_id: str = "fixture") -> list[EpisodeRecord]:
    rng = np.random.default_rng(seed)
    if isinstance(lengths, int):
        lengths = [lengths] * n_episodes
    recs = []
    for e, t in enumerate(lengths):
        states = random_ropes(rng, t + 1)
        active, index, delta = random_actions(rng, t)
        recs.append(EpisodeRecord.from_actions(
            first_id + e, states, active, index, delta, source=source, rope_id=rope_id,
            recipe_id=recipe_id))
    return recs


def write_dataset(root: Path, records: Sequence[EpisodeRecord], *,
                  target_shard_bytes: int | None = None, row_group_bytes: int | None = None
                  ) -> Path:
    kwargs = {}
    if target_shard_bytes:
        kwargs["target_shard_bytes"] = target_shard_bytes
    if row_group_bytes:
        kwargs["row_group_bytes"] = row_group_bytes
    with DatasetWriter(root, source={"kind": "fixture"}, write_mcap=False, **kwargs) as w:
        for r in records:
            w.add(r)
    return root
