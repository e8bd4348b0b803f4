"""The action law of the paper (Sec. IV-A) and the initial-shape law, as pure samplers.

Everything an episode does is drawn from `numpy.random.SeedSequence([seed, episode])` (plus an
attempt number when a failed episode is regenerated), so episode e of a recipe and seed is the same
whatever the batch size, device or resume point. Shape and actions use separate child streams:
rejection sampling of the shape never shifts the actions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEFT_ONLY, RIGHT_ONLY, BIMANUAL = 0, 1, 2


@dataclass(frozen=True)
class ActionLaw:
    """The paper's action law (Sec. IV-A): 40 % left only, 40 % right only, 20 % both; index
    uniform over the rope's segments; |delta| ~ U[5, 30] mm; bimanual grasps >= 10 apart.

    The one action-law type: a recipe's [actions] section is one (`sim.recipe`), the sampler
    draws from one, and the manifest's `ActionRules` take their delta and gap bounds from its
    defaults. The segment count belongs to the rope, so the sampler is given it.
    """

    p_left: float = 0.4
    p_right: float = 0.4
    p_both: float = 0.2
    delta_min: float = 0.005
    delta_max: float = 0.030
    min_bimanual_gap: int = 10


@dataclass(frozen=True)
class ShapeLaw:
    """Random planar curve: AR(1) curvature per joint, rejected while any two parts touch.

    The one initial-shape type: a recipe's [initial_shape] table is one (`sim.recipe`) and the
    sampler draws from one. As with `ActionLaw`, the rope's geometry (segment count, length,
    radius) belongs to the rope, so the sampler is given it. Field order is the recorded JSON's.
    """

    law: str = "ar1_curvature"  # the only law so far; recorded so a new one cannot be confused
    curvature_std_max: float = 0.25  # rad per joint; per episode std ~ U[0, max]
    curvature_correlation: float = 0.9  # AR(1) coefficient between neighbouring joints
    min_clearance: float = 0.0105  # m between centreline samples >= 3 segments apart
    center_jitter: float = 0.05  # m, centroid uniform in [-j, j]^2
    max_tries: int = 1000


@dataclass(frozen=True)
class EpisodeActions:
    """T actions in the stored form: idle hand = index 0, delta (0, 0)."""

    active: np.ndarray  # (T, 2) bool
    index: np.ndarray  # (T, 2) int16
    delta: np.ndarray  # (T, 2, 2) float32, metres
    mode: np.ndarray  # (T,) int8: LEFT_ONLY, RIGHT_ONLY, BIMANUAL


def episode_seed(seed: int, episode: int, attempt: int = 0) -> np.random.SeedSequence:
    """Seed of one episode; attempt k > 0 is the k-th regeneration after a failed simulation."""
    key = [int(seed), int(episode)] if attempt == 0 else [int(seed), int(episode), int(attempt)]
    return np.random.SeedSequence(key)


def episode_rngs(
    seed: int, episode: int, attempt: int = 0
) -> tuple[np.random.Generator, np.random.Generator]:
    """(shape rng, action rng) of one episode: independent child streams."""
    shape_ss, action_ss = episode_seed(seed, episode, attempt).spawn(2)
    return np.random.default_rng(shape_ss), np.random.default_rng(action_ss)


def sample_actions(
    rng: np.random.Generator, n: int, law: ActionLaw, n_segments: int = 70
) -> EpisodeActions:
    """Draw n transitions' actions on a rope of `n_segments`; bimanual index pairs are redrawn
    until far enough apart."""
    u = rng.random(n)
    mode = np.where(
        u < law.p_left, LEFT_ONLY, np.where(u < law.p_left + law.p_right, RIGHT_ONLY, BIMANUAL)
    ).astype(np.int8)
    active = np.stack([mode != RIGHT_ONLY, mode != LEFT_ONLY], axis=1)
    index = rng.integers(0, n_segments, size=(n, 2))
    while True:
        bad = (mode == BIMANUAL) & (np.abs(index[:, 0] - index[:, 1]) < law.min_bimanual_gap)
        k = int(bad.sum())
        if k == 0:
            break
        index[bad] = rng.integers(0, n_segments, size=(k, 2))
    theta = rng.uniform(0.0, 2.0 * np.pi, size=(n, 2))
    mag = rng.uniform(law.delta_min, law.delta_max, size=(n, 2))
    delta = np.stack([mag * np.cos(theta), mag * np.sin(theta)], axis=-1)
    index = np.where(active, index, 0).astype(np.int16)
    delta = np.where(active[..., None], delta, 0.0).astype(np.float32)
    return EpisodeActions(active=active, index=index, delta=delta, mode=mode)


def centreline_samples(nodes: np.ndarray) -> np.ndarray:
    """Nodes and segment midpoints interleaved: (2N+1, 2), half a segment apart."""
    mids = 0.5 * (nodes[1:] + nodes[:-1])
    out = np.empty((len(nodes) + len(mids), nodes.shape[1]), dtype=nodes.dtype)
    out[0::2] = nodes
    out[1::2] = mids
    return out


def min_clearance(nodes: np.ndarray, min_index_gap: int = 3) -> float:
    """Smallest distance between centreline samples at least `min_index_gap` segments apart."""
    pts = centreline_samples(nodes[:, :2])
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    k = np.arange(len(pts))
    far = np.abs(k[:, None] - k[None, :]) >= 2 * min_index_gap
    return float(d[far].min()) if far.any() else float("inf")


def sample_initial_shape(
    rng: np.random.Generator, law: ShapeLaw, *, n_segments: int = 70,
    segment_length: float = 0.01, radius: float = 0.005,
) -> np.ndarray:
    """Node points (N+1, 3) of a planar rope of `n_segments` segments of `segment_length`
    lying on the table (z = `radius`), no self-contact."""
    n = n_segments
    for _ in range(law.max_tries):
        sigma = rng.uniform(0.0, law.curvature_std_max)
        rho = law.curvature_correlation
        eps = rng.standard_normal(n - 1)
        kappa = np.empty(n - 1)
        kappa[0] = sigma * eps[0]
        for j in range(1, n - 1):
            kappa[j] = rho * kappa[j - 1] + np.sqrt(1.0 - rho * rho) * sigma * eps[j]
        heading = rng.uniform(0.0, 2.0 * np.pi) + np.concatenate([[0.0], np.cumsum(kappa)])
        steps = segment_length * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        xy = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
        jitter = rng.uniform(-law.center_jitter, law.center_jitter, size=2)
        if min_clearance(xy) < law.min_clearance:
            continue
        xy = xy - xy.mean(axis=0) + jitter
        return np.column_stack([xy, np.full(n + 1, radius)])
    raise RuntimeError(f"no self-contact-free rope shape found in {law.max_tries} tries")
