"""Random but schema-valid episodes for tests and benchmarks of the store and loaders.

These are NOT physics: states are random planar chains with exact 0.01 m spacing resting at
z = radius, and actions follow the paper's action law bounds. Use `dlo-data generate` for data.
"""

from __future__ import annotations

import numpy as np

from dlo_data.records import EpisodeRecord


def random_chain(rng: np.random.Generator, n: int = 70, seg: float = 0.01) -> np.ndarray:
    """A smooth random planar chain of n points, spacing exactly `seg`, at z = 0.005."""
    turn = np.cumsum(rng.normal(0.0, 0.15, size=n - 1)) + rng.uniform(0, 2 * np.pi)
    steps = np.stack([np.cos(turn), np.sin(turn)], axis=-1) * seg
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)], axis=0)
    xy += rng.uniform(-0.1, 0.1, size=2) - xy.mean(axis=0)
    return np.concatenate([xy, np.full((n, 1), 0.005)], axis=1).astype(np.float32)


def random_actions(
    rng: np.random.Generator, t: int, n: int = 70
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(active, index, delta) following the 40/40/20 law, |delta| in [5, 30] mm, gap >= 10."""
    mode = rng.choice(3, size=t, p=[0.4, 0.4, 0.2])
    active = np.stack([mode != 1, mode != 0], axis=1)
    index = rng.integers(0, n, size=(t, 2))
    for i in np.flatnonzero(mode == 2):
        while abs(int(index[i, 0]) - int(index[i, 1])) < 10:
            index[i] = rng.integers(0, n, size=2)
    ang = rng.uniform(0, 2 * np.pi, size=(t, 2))
    mag = rng.uniform(0.005, 0.030, size=(t, 2))
    delta = np.stack([np.cos(ang), np.sin(ang)], axis=-1) * mag[..., None]
    return active, index, delta.astype(np.float32)


def random_episode(
    episode_id: int, t: int = 56, *, seed: int = 0, source: str = "sim", rope_id: str = "synthetic"
) -> EpisodeRecord:
    rng = np.random.default_rng([seed, episode_id])
    states = np.stack([random_chain(rng) for _ in range(t + 1)])
    active, index, delta = random_actions(rng, t)
    return EpisodeRecord.from_actions(
        episode_id, states, active, index, delta, source=source, rope_id=rope_id,
        recipe_id="synthetic", timestamps=np.arange(t + 1, dtype=np.float64) * 2.0,
        diagnostics={"settle_time": rng.uniform(0.2, 1.0, size=t).astype(np.float32),
                     "settle_timed_out": np.zeros(t, dtype=bool)},
    )
