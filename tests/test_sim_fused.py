"""The fused VBD path (`solver.path = "fused"`) simulates exactly what Newton's path simulates.

A user switching paths for speed must get the same episodes: on CPU the fused schedule adds the
same numbers in the same order as Newton's launches, so every pose agrees bit for bit through the
initial settle and into a grasp (kinematic segments, contacts, both colours); the block barriers
hold with several threads per world (Warp runs them as fibers on CPU); a recorded episode is the
same; and models the path does not cover are refused, not simulated differently.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dlo_data.errors import RecipeError
from dlo_data.sim.recipe import load_recipe, with_overrides

pytestmark = pytest.mark.slow
FRAMES = (1, 40, 90)  # first frame; initial settle; the grasp is held by frame ~60-90


def _poses(path: str, lanes: int | None, monkeypatch) -> list[np.ndarray]:
    pytest.importorskip("newton")
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.episodes import episode_load, plan_episode

    if lanes is not None:
        monkeypatch.setenv("DLO_DATA_FUSED_LANES", str(lanes))
    recipe = with_overrides(load_recipe("forwarddlo"), [f"solver.path={path}"])
    runner = BatchRunner(recipe, 2, "cpu")
    runner.load([0, 1], [episode_load(recipe, *plan_episode(recipe, 7, e)) for e in range(2)])
    out, done = [], 0
    for f in FRAMES:
        runner.run_frames(f - done)
        done = f
        out.append(np.concatenate([runner.world.state_0.body_q.numpy(),
                                   runner.world.state_0.body_qd.numpy()], axis=1))
    assert (runner.phases() >= 2).all(), "the worlds never reached the manipulation"
    return out


def test_fused_path_equals_newton_bit_for_bit_on_cpu(monkeypatch):
    newton_path = _poses("newton", None, monkeypatch)
    fused_path = _poses("fused", 1, monkeypatch)
    for f, a, b in zip(FRAMES, newton_path, fused_path):
        assert np.isfinite(a).all()
        assert np.array_equal(a, b), f"frame {f}: max |d| {np.abs(a - b).max():.3e}"
    assert np.abs(newton_path[-1] - newton_path[0]).max() > 1e-3  # the rope really moved


def test_block_barriers_hold_with_several_threads_per_world(monkeypatch):
    one = _poses("fused", 1, monkeypatch)
    several = _poses("fused", 4, monkeypatch)
    for a, b in zip(one, several):
        assert np.array_equal(a, b)


def test_recorded_episode_is_the_same_on_both_paths():
    pytest.importorskip("newton")
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes

    base = dataclasses.replace(load_recipe("forwarddlo"), transitions=1)
    recs = {}
    for path in ("newton", "fused"):
        recipe = with_overrides(base, [f"solver.path={path}"])
        runner = BatchRunner(recipe, 1, "cpu")
        recs[path] = list(run_episodes(recipe, 3, [0], runner))
    (a,), (b,) = recs["newton"], recs["fused"]
    assert a.states.shape == (2, 70, 3)
    assert np.array_equal(a.states, b.states)
    assert np.array_equal(a.diagnostics["settle_time"], b.diagnostics["settle_time"])


def test_unknown_solver_path_is_a_recipe_error():
    with pytest.raises(RecipeError, match="path must be one of newton, fused"):
        with_overrides(load_recipe("forwarddlo"), ["solver.path=fast"])


def test_fused_path_refuses_a_model_it_does_not_cover():
    pytest.importorskip("newton")
    import newton

    from dlo_data.sim.fused import FusedCableVBD

    b = newton.ModelBuilder()
    body = b.add_body()
    b.add_shape_sphere(body, radius=0.1)
    b.add_particle((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 1.0)  # particles are not the rope's
    b.color()
    model = b.finalize(device="cpu")
    with pytest.raises(ValueError, match="particles"):
        FusedCableVBD(model, bodies_per_world=1, lanes=1, iterations=2)
