"""The rope-only body solve and joint duals (`DLO_DATA_ROPE_KERNELS=1`) change speed, not episodes.

They are derived at run time from the installed Newton's source by anchored text edits
(dlo_data/sim/rod_kernels.py). What must hold: a forwarddlo world gives the same body states bit
for bit with and without them on CPU; a model with another joint type keeps Newton's kernels;
an anchor that no longer matches refuses the derivation with one line and Newton's kernels run;
and compiled for sm_90 the derived kernels really use fewer registers (the reason they exist).
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

wp = pytest.importorskip("warp")
newton = pytest.importorskip("newton")

from dlo_data.sim import rod_kernels  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _states(monkeypatch, on: bool):
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes
    from dlo_data.sim.recipe import load_recipe

    monkeypatch.setenv(rod_kernels.ENV, "1" if on else "0")
    recipe = dataclasses.replace(load_recipe("forwarddlo"), transitions=1)
    runner = BatchRunner(recipe, 2, "cpu")
    swapped = getattr(runner.world.solver, "_dlo_rope_kernels", None)
    assert (swapped is not None) == on
    records = sorted(run_episodes(recipe, 3, [0, 1], runner), key=lambda r: r.episode_id)
    s = runner.world.state_0
    return records, s.body_q.numpy().copy(), s.body_qd.numpy().copy()


@pytest.mark.slow
def test_two_world_episode_is_bit_identical_with_the_rope_kernels(monkeypatch):
    import newton._src.solvers.vbd.solver_vbd as sv

    newton_duals = sv.update_duals_joint
    rec_a, q_a, qd_a = _states(monkeypatch, on=False)
    rec_b, q_b, qd_b = _states(monkeypatch, on=True)
    solve, duals = rod_kernels.rope_kernels()
    assert solve.module.execs and duals.module.execs, "the rope kernels never ran"
    assert sv.update_duals_joint is newton_duals, "Newton's global duals kernel left swapped"
    assert len(rec_a) == len(rec_b) == 2
    for a, b in zip(rec_a, rec_b):
        assert np.array_equal(a.states, b.states)
    assert np.array_equal(q_a, q_b) and np.array_equal(qd_a, qd_b)


def test_off_by_default_changes_nothing():
    assert rod_kernels.apply_from_env(object(), object(), environ={}) is None
    assert rod_kernels.apply_from_env(object(), object(), environ={rod_kernels.ENV: "0"}) is None
    assert rod_kernels.enabled({rod_kernels.ENV: "1"})


def _tiny_model(joint: str):
    b = newton.ModelBuilder()
    xform = wp.transform((0.0, 0.0, 1.0), wp.quat_identity())
    body = b.add_link(xform=xform) if joint == "revolute" else b.add_body(xform=xform)
    b.add_shape_sphere(body, radius=0.1)
    if joint == "revolute":
        b.add_articulation([b.add_joint_revolute(-1, body, axis=(0.0, 0.0, 1.0))])
    b.color()
    return b.finalize(device="cpu")


def test_a_model_with_another_joint_type_keeps_newtons_kernels(capsys):
    model = _tiny_model("revolute")
    solver = newton.solvers.SolverVBD(model)
    before = solver._solve_rigid_body_kernel
    note = rod_kernels.apply_from_env(solver, model, environ={rod_kernels.ENV: "1"})
    assert "not applied" in note and "REVOLUTE" in note
    assert solver._solve_rigid_body_kernel is before
    assert not hasattr(solver, "_dlo_rope_kernels")
    assert capsys.readouterr().err.strip() == note


def test_only_free_joints_is_not_a_rope():
    assert "not exactly ROD and FREE" in rod_kernels.refusal(_tiny_model("free"))


def test_an_anchor_that_does_not_match_falls_back_with_its_name(monkeypatch, capsys):
    from dlo_data.sim.recipe import load_recipe
    from dlo_data.sim.world import build_world

    sources = rod_kernels.newton_sources()
    broken = dict(sources, solve=sources["solve"].replace("return solve_rigid_body", "return x"))
    with pytest.raises(rod_kernels.RopeKernelsUnavailable, match="solve factory return"):
        rod_kernels.derive_sources(broken)
    twice = dict(sources, duals=sources["duals"] + sources["duals"])
    with pytest.raises(rod_kernels.RopeKernelsUnavailable, match="duals type gate.*2 times"):
        rod_kernels.derive_sources(twice)

    world = build_world(load_recipe("forwarddlo"), 1, "cpu")
    before = world.solver._solve_rigid_body_kernel
    monkeypatch.setattr(rod_kernels, "newton_sources", lambda: broken)
    rod_kernels.rope_kernels.cache_clear()
    try:
        note = rod_kernels.apply_from_env(world.solver, world.model, {rod_kernels.ENV: "1"})
    finally:
        rod_kernels.rope_kernels.cache_clear()
    assert capsys.readouterr().err.strip() == note
    assert note.startswith("rope kernels: not applied, Newton's kernels run")
    assert "solve factory return" in note
    assert world.solver._solve_rigid_body_kernel is before


def test_another_newton_version_is_refused(monkeypatch):
    monkeypatch.setattr(newton, "__version__", "9.0.0")
    rod_kernels.rope_kernels.cache_clear()
    try:
        with pytest.raises(rod_kernels.RopeKernelsUnavailable, match="Newton 9.0.0"):
            rod_kernels.rope_kernels()
    finally:
        rod_kernels.rope_kernels.cache_clear()


def test_a_derived_source_that_does_not_build_is_refused(monkeypatch):
    real = rod_kernels.derive_sources
    monkeypatch.setattr(rod_kernels, "derive_sources",
                        lambda s: {**real(s), "duals": "def update_duals_rod_joint(:\n"})
    rod_kernels.rope_kernels.cache_clear()
    try:
        with pytest.raises(rod_kernels.RopeKernelsUnavailable, match="does not build: SyntaxError"):
            rod_kernels.rope_kernels()
    finally:
        rod_kernels.rope_kernels.cache_clear()


def test_derived_sources_keep_only_the_rod_branch():
    src = rod_kernels.derive_sources(rod_kernels.newton_sources())
    for text in (src["force_hessian"], src["duals"]):
        assert "if jt != JointType.ROD:\n" in text
        assert "JointType.BALL" not in text and "JointType.REVOLUTE" not in text
    assert "evaluate_rod_joint_force_hessian(" in src["solve"]
    assert "functools.cache" not in src["solve"]


@pytest.mark.slow
def test_rope_kernels_compile_for_sm90_with_fewer_registers(tmp_path):
    spec = importlib.util.spec_from_file_location("kernel_resources",
                                                  REPO / "benchmarks" / "kernel_resources.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    tool.configure_like_the_solver()
    import newton._src.solvers.vbd.rigid_vbd_kernels as rk

    solve, duals = rod_kernels.rope_kernels()
    for generic, rope in ((rk.create_solve_rigid_body(False), solve),
                          (rk.update_duals_joint, duals)):
        rod_kernels.adopt_options(rope, generic)
        (g, *_), _ = tool._compile(generic.module, 90, tmp_path)
        (r, *_), _ = tool._compile(rope.module, 90, tmp_path)
        assert r["registers"] < g["registers"], (g, r)
        assert r["code_bytes"] < g["code_bytes"], (g, r)
