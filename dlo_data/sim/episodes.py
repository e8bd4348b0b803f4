"""From (recipe, seed, episode, attempt) to the device's episode load, and from a harvest back to
an `EpisodeRecord` with the per-transition diagnostics of the schema.
"""

from __future__ import annotations

import numpy as np

from dlo_data.actions import (
    EpisodeActions,
    episode_rngs,
    sample_actions,
    sample_initial_shape,
)
from dlo_data.records import EpisodeRecord
from dlo_data.schema import HANDS
from dlo_data.sim.batch import EpisodeLoad, Harvest
from dlo_data.sim.frames import rope_poses
from dlo_data.sim.recipe import Recipe


def plan_episode(
    recipe: Recipe, seed: int, episode: int, attempt: int = 0
) -> tuple[np.ndarray, EpisodeActions]:
    """Initial node points (N+1, 3) and the T actions: a pure function of its arguments."""
    shape_rng, action_rng = episode_rngs(seed, episode, attempt)
    r = recipe.rope
    nodes = sample_initial_shape(shape_rng, recipe.shape, n_segments=r.segments,
                                 segment_length=r.segment_length, radius=r.radius)
    actions = sample_actions(action_rng, recipe.transitions, recipe.actions, recipe.rope.segments)
    return nodes, actions


def episode_load(recipe: Recipe, nodes: np.ndarray, actions: EpisodeActions) -> EpisodeLoad:
    return EpisodeLoad(
        poses=rope_poses(nodes),
        active=actions.active,
        index=actions.index,
        delta=actions.delta,
    )


def hand_diagnostics(
    actions: EpisodeActions, start: np.ndarray, h: Harvest, hand: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Release pose, settled pose and XY error vs the commanded target; NaN for an idle hand.

    The commanded target of a grasped segment is its position when the transition began plus
    delta in XY; `start` is the recorded state before each transition (T, N, 3).
    """
    t = actions.active.shape[0]
    act = actions.active[:, hand]
    idx = actions.index[:, hand].astype(np.int64)
    p0 = start[np.arange(t), idx]  # (T, 3)
    target = p0[:, :2] + actions.delta[:, hand]
    release = np.where(act[:, None], h.release_pos[:, hand], np.nan).astype(np.float32)
    settled = np.where(act[:, None], h.settled_pos[:, hand], np.nan).astype(np.float32)
    err = np.linalg.norm(settled[:, :2] - target, axis=1).astype(np.float32)
    return release, settled, err


def to_record(
    recipe: Recipe,
    episode: int,
    seed: int,
    attempt: int,
    actions: EpisodeActions,
    h: Harvest,
) -> EpisodeRecord:
    """Assemble the stored episode: states, actions, simulated time stamps and diagnostics."""
    dt = recipe.solver.frame_dt
    diags: dict[str, np.ndarray] = {
        "settle_time": (h.settle_frames * dt).astype(np.float32),
        "settle_timed_out": h.timed_out.astype(bool),
        "max_motion": h.max_motion.astype(np.float32),
    }
    for hand, name in enumerate(HANDS):
        rel, sett, err = hand_diagnostics(actions, h.states[:-1], h, hand)
        diags[f"{name}_release_pos"] = rel
        diags[f"{name}_settled_pos"] = sett
        diags[f"{name}_target_error"] = err
    return EpisodeRecord.from_actions(
        episode,
        h.states,
        actions.active,
        actions.index,
        actions.delta,
        source="sim",
        rope_id=f"sim:{recipe.name}",
        recipe_id=recipe.name,
        timestamps=h.frames.astype(np.float64) * dt,
        diagnostics=diags,
        meta={"seed": int(seed), "attempt": int(attempt), "sub_seed": sub_seed(seed, episode,
                                                                              attempt)},
    )


def sub_seed(seed: int, episode: int, attempt: int) -> list[int]:
    """The SeedSequence entropy that produced an episode (recorded so it can be replayed)."""
    return [int(seed), int(episode)] if attempt == 0 else [int(seed), int(episode), int(attempt)]
