"""The action law and initial-shape law reproduce the paper's distributions (Sec. IV-A).

Over 100,000+ draws: the 40/40/20 split within one point, |delta| uniform on [5, 30] mm (KS),
directions uniform on [0, 2 pi) (KS), grasp indices uniform over 70 segments (chi-square), every
bimanual pair >= 10 segments apart; and every draw is a pure function of (seed, episode).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from dlo_data.actions import (
    BIMANUAL,
    LEFT_ONLY,
    RIGHT_ONLY,
    ActionLaw,
    ShapeLaw,
    episode_rngs,
    min_clearance,
    sample_actions,
    sample_initial_shape,
)

LAW = ActionLaw()
N_DRAWS = 120_000


@pytest.fixture(scope="module")
def draws():
    """Many episodes' actions, concatenated, drawn the way the generator draws them."""
    parts = [sample_actions(episode_rngs(7, e)[1], 56, LAW) for e in range(N_DRAWS // 56 + 1)]
    return (
        np.concatenate([p.active for p in parts]),
        np.concatenate([p.index for p in parts]),
        np.concatenate([p.delta for p in parts]),
        np.concatenate([p.mode for p in parts]),
    )


def test_split_is_40_40_20(draws):
    active, _, _, mode = draws
    n = len(mode)
    assert n >= 100_000
    for m, p in ((LEFT_ONLY, 0.4), (RIGHT_ONLY, 0.4), (BIMANUAL, 0.2)):
        assert abs((mode == m).mean() - p) < 0.01
    assert active.any(axis=1).all(), "a transition without an active hand"
    np.testing.assert_array_equal(active[:, 0], mode != RIGHT_ONLY)
    np.testing.assert_array_equal(active[:, 1], mode != LEFT_ONLY)


def test_magnitudes_uniform_5_to_30_mm(draws):
    active, _, delta, _ = draws
    mag = np.linalg.norm(delta[active].astype(np.float64), axis=-1)
    assert mag.min() >= 0.005 - 1e-7 and mag.max() <= 0.030 + 1e-7
    ks = stats.kstest(mag, stats.uniform(loc=0.005, scale=0.025).cdf)
    assert ks.pvalue > 1e-3, ks


def test_directions_uniform(draws):
    active, _, delta, _ = draws
    d = delta[active].astype(np.float64)
    theta = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    ks = stats.kstest(theta, stats.uniform(loc=0.0, scale=2 * np.pi).cdf)
    assert ks.pvalue > 1e-3, ks


def test_indices_uniform_over_70(draws):
    """Single-hand grasps: uniform over the 70 segments (chi-square)."""
    active, index, _, mode = draws
    single = np.concatenate([index[mode == LEFT_ONLY, 0], index[mode == RIGHT_ONLY, 1]])
    counts = np.bincount(single, minlength=70)
    assert len(counts) == 70 and single.min() >= 0
    chi = stats.chisquare(counts)
    assert chi.pvalue > 1e-3, chi
    # bimanual pairs are uniform over the allowed pairs: the gap law is a rejection, not a shift
    both = index[mode == BIMANUAL].astype(int)
    gap = np.abs(both[:, 0] - both[:, 1])
    allowed = np.array([(i, j) for i in range(70) for j in range(70) if abs(i - j) >= 10])
    expect = np.bincount(np.abs(allowed[:, 0] - allowed[:, 1]), minlength=70)[10:]
    seen = np.bincount(gap, minlength=70)[10:]
    chi = stats.chisquare(seen, expect / expect.sum() * seen.sum())
    assert chi.pvalue > 1e-3, chi


def test_bimanual_pairs_at_least_10_apart(draws):
    active, index, _, mode = draws
    both = mode == BIMANUAL
    assert both.sum() > 20_000
    gap = np.abs(index[both, 0].astype(int) - index[both, 1].astype(int))
    assert gap.min() >= 10


def test_idle_hand_is_index_0_delta_0(draws):
    active, index, delta, _ = draws
    assert (index[~active] == 0).all()
    assert (delta[~active] == 0).all()
    assert delta.dtype == np.float32 and np.isfinite(delta).all()


def test_episode_draws_are_independent_of_batching_and_order():
    """Episode e's actions and shape depend on (seed, e, attempt) only."""
    law, shape = ActionLaw(), ShapeLaw()

    def episode(seed: int, e: int, attempt: int = 0):
        srng, arng = episode_rngs(seed, e, attempt)
        return sample_initial_shape(srng, shape), sample_actions(arng, 56, law)

    forward = {e: episode(3, e) for e in range(12)}
    for e in reversed(range(12)):  # another order, another "batch"
        nodes, acts = episode(3, e)
        np.testing.assert_array_equal(nodes, forward[e][0])
        np.testing.assert_array_equal(acts.index, forward[e][1].index)
        np.testing.assert_array_equal(acts.delta, forward[e][1].delta)
    assert not np.array_equal(episode(4, 0)[1].delta, forward[0][1].delta)
    assert not np.array_equal(episode(3, 0, attempt=1)[0], forward[0][0])


def test_initial_shapes_are_planar_equidistant_and_free_of_self_contact():
    law = ShapeLaw()
    rng = np.random.default_rng(0)
    turning = []
    for _ in range(200):
        nodes = sample_initial_shape(rng, law)
        assert nodes.shape == (71, 3)
        np.testing.assert_allclose(nodes[:, 2], 0.005)  # the sampler's default radius
        seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
        np.testing.assert_allclose(seg, 0.01, rtol=1e-9)
        assert min_clearance(nodes) >= law.min_clearance
        h = np.unwrap(np.arctan2(*np.diff(nodes[:, :2], axis=0).T[::-1]))
        turning.append(abs(h[-1] - h[0]))
    turning = np.array(turning)
    # the law spans nearly straight ropes to strongly curved ones
    assert turning.min() < 0.5 and turning.max() > 3.0
