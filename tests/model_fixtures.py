"""A TEST FIXTURE of learnable rope dynamics for the model tests. Not generator output.

`dlo-data generate` (Newton) costs seconds per transition on a CPU, too slow for a test that must
train a model. This analytic response has the structure a rope model has to learn and nothing
else: the grasped segment moves by exactly delta, the rest of the rope follows with a weight
exp(-|j - i| / DECAY) along the chain, then the 0.01 m spacing is restored by follow-the-leader
projection outward from the grasp (so far segments are dragged along only when the rope pulls
taut). Hands act one after the other (left, then right). Everything stays on the table.

The response is nonlinear in the state (the projection depends on the shape) and differs from
the model's own inputs (DECAY is not the model's tau), so beating the zero-order hold on held-out
episodes means the model learned it rather than copying an input.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dlo_data.records import EpisodeRecord
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_actions, random_chain

DECAY = 8.0  # segments
SEGMENT = 0.01  # metres


def _follow(s: np.ndarray, order: range) -> None:
    """Pull each segment of `order` to SEGMENT from its predecessor, keeping its direction."""
    prev = order.start - order.step
    for k in order:
        v = s[k, :2] - s[prev, :2]
        s[k, :2] = s[prev, :2] + SEGMENT * v / max(float(np.linalg.norm(v)), 1e-9)
        prev = k


def drag(state: np.ndarray, index: int, delta: np.ndarray) -> np.ndarray:
    """The fixture's response of a resting rope (70, 3) to one hand's drag."""
    s = state.astype(np.float64).copy()
    j = np.arange(s.shape[0])
    s[:, :2] += np.exp(-np.abs(j - index) / DECAY)[:, None] * delta
    _follow(s, range(index + 1, s.shape[0]))
    _follow(s, range(index - 1, -1, -1))
    return s


def respond(state: np.ndarray, active: np.ndarray, index: np.ndarray,
            delta: np.ndarray) -> np.ndarray:
    """One bimanual transition: left hand, then right hand."""
    s = state.astype(np.float64)
    for hand in (0, 1):
        if active[hand]:
            s = drag(s, int(index[hand]), delta[hand].astype(np.float64))
    return s.astype(np.float32)


def fixture_episode(episode_id: int, t: int, seed: int = 0) -> EpisodeRecord:
    rng = np.random.default_rng([seed, episode_id])
    states = [random_chain(rng)]
    active, index, delta = random_actions(rng, t)
    for k in range(t):
        states.append(respond(states[-1], active[k], index[k], delta[k]))
    return EpisodeRecord.from_actions(
        episode_id, np.stack(states), active, index, delta, source="sim", rope_id="fixture",
        recipe_id="analytic-fixture")


def write_fixture_dataset(root: Path, episodes: int, t: int, seed: int = 0) -> Path:
    with DatasetWriter(root, source={"kind": "test-fixture", "law": "analytic drag"},
                       write_mcap=False) as w:
        for e in range(episodes):
            w.add(fixture_episode(e, t, seed))
    return root


def one_thread_and_private_cache(tmp_path_factory) -> Iterator[None]:
    """One torch thread (2-core CI boxes thrash with more) and a column cache of our own.

    Used as a module-scoped autouse fixture by the model tests.
    """
    import torch

    threads, cache = torch.get_num_threads(), os.environ.get("DLO_DATA_CACHE")
    torch.set_num_threads(1)
    os.environ["DLO_DATA_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield
    torch.set_num_threads(threads)
    if cache is None:
        os.environ.pop("DLO_DATA_CACHE", None)
    else:
        os.environ["DLO_DATA_CACHE"] = cache
