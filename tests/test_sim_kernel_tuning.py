"""Register caps on Newton's kernels (`DLO_DATA_CUDA_MAX_REGISTERS`) change speed, never episodes.

A user who sets a cap to make generation faster on a GPU must get the same dataset. A cap tells
NVCC how many registers a thread may hold; it changes no operation. On CPU Warp ignores it, so
the check here is that a capped run gives the very same episodes bit for bit. The option also has
to reach the kernels: it must change the module hash, or Warp would reuse the uncapped binary. The
CUDA side (the cubin really is capped) is checked in tests/test_kernel_resources.py. Bad settings
are refused with one line naming the variable, before anything is changed.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dlo_data.sim.kernel_tuning import (
    ENV,
    HOT_KERNELS,
    KernelTuningError,
    apply_from_env,
    apply_register_caps,
    newton_kernels,
    parse_caps,
    reset_register_caps,
)

REPO = Path(__file__).resolve().parents[1]
CAPS = ("accumulate_body_body_contacts_per_body=128,solve_rigid_body=168,"
        "update_duals_joint=96,update_duals_body_body_contacts=96")


@pytest.fixture
def restore():
    yield
    reset_register_caps()


def test_caps_are_parsed_from_name_equals_count_pairs():
    assert parse_caps(CAPS) == {"accumulate_body_body_contacts_per_body": 128,
                                "solve_rigid_body": 168, "update_duals_joint": 96,
                                "update_duals_body_body_contacts": 96}
    assert parse_caps(" solve_rigid_body = 64 , ") == {"solve_rigid_body": 64}
    for nothing in (None, "", "  ", "none", "None"):
        assert parse_caps(nothing) == {}
    assert apply_from_env({}) == {} and apply_from_env({ENV: ""}) == {}


@pytest.mark.parametrize("text, says", [
    ("solve_rigid_body", "is not name=N"),
    ("=128", "is not name=N"),
    ("solve_rigid_body=lots", "must be an integer"),
    ("solve_rigid_body=8", "must be 16..255"),
    ("solve_rigid_body=256", "must be 16..255"),
    ("solve_rigid_body=64,solve_rigid_body=96", "given twice"),
])
def test_a_malformed_setting_is_one_line_naming_the_variable(text, says):
    with pytest.raises(KernelTuningError, match=says) as err:
        parse_caps(text)
    assert str(err.value).startswith(f"{ENV}: ") and "\n" not in str(err.value)
    assert err.value.exit_code == 2


def test_the_hot_kernels_are_found_by_their_function_names():
    pytest.importorskip("newton")
    kernels = newton_kernels()
    for name in HOT_KERNELS:
        assert kernels[name], name
    # both tendon variants of the body solve: the solver picks one by model.tendon_count
    assert len(kernels["solve_rigid_body"]) == 2


def test_an_unknown_kernel_is_refused_before_anything_changes(restore):
    pytest.importorskip("newton")
    kernels = newton_kernels()
    before = dict(kernels["solve_rigid_body"][0].options)
    with pytest.raises(KernelTuningError, match="no Newton rigid VBD kernel named no_such") as err:
        apply_register_caps({"solve_rigid_body": 96, "no_such_kernel": 64})
    assert "solve_rigid_body" in str(err.value) and "\n" not in str(err.value)
    assert kernels["solve_rigid_body"][0].options == before


def test_a_cap_changes_the_module_hash_and_reset_puts_it_back(restore):
    pytest.importorskip("newton")
    (kernel, *_) = newton_kernels()["update_duals_joint"]
    plain = kernel.module.get_module_hash()
    applied = apply_register_caps({"update_duals_joint": 64})
    assert applied == {kernel.key: 64} and kernel.options["cuda_max_registers"] == 64
    capped = kernel.module.get_module_hash()
    assert capped != plain  # a new binary: Warp cannot reuse the uncapped one from its cache
    apply_register_caps({"update_duals_joint": 96})
    assert kernel.module.get_module_hash() not in (plain, capped)
    reset_register_caps()
    assert "cuda_max_registers" not in kernel.options
    assert kernel.module.get_module_hash() == plain


def test_each_build_gets_the_caps_the_variable_names_now(restore):
    pytest.importorskip("newton")
    kernels = newton_kernels()
    joint, solve = kernels["update_duals_joint"][0], kernels["solve_rigid_body"][0]
    apply_from_env({ENV: "update_duals_joint=64"})
    assert joint.options["cuda_max_registers"] == 64
    with pytest.raises(KernelTuningError):
        apply_from_env({ENV: "update_duals_joint=96,no_such_kernel=64"})
    assert joint.options["cuda_max_registers"] == 64  # a bad setting changed nothing
    apply_from_env({ENV: "solve_rigid_body=128"})
    assert "cuda_max_registers" not in joint.options
    assert solve.options["cuda_max_registers"] == 128
    apply_from_env({})
    assert "cuda_max_registers" not in solve.options


def test_generate_refuses_an_unknown_kernel_in_one_line(tmp_path):
    pytest.importorskip("newton")
    out = tmp_path / "ds"
    env = {**os.environ, ENV: "solve_rigid_bodies=128", "PYTHONPATH": str(REPO)}
    p = subprocess.run([sys.executable, "-m", "dlo_data.cli", "generate", "--recipe", "quick",
                        "--out", str(out), "--episodes", "1", "--device", "cpu"],
                       capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 2, p.stderr
    # the progress bar is already up when the world build reads the variable: one error line
    lines = [ln for ln in p.stderr.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith(f"error: {ENV}: no Newton rigid VBD kernel named solve_rigid_bodies")
    assert not (out / "manifest.json").exists()
    assert "Traceback" not in p.stderr


def test_benchmark_variants_are_checked_before_any_runs():
    pytest.importorskip("newton")
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "generate.py"), "--device",
                        "cpu", "--worlds", "1", "--max-registers-variants",
                        "none;solve_rigid_body=168;update_duals_joints=96"],
                       capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert p.returncode == 2, p.stderr
    assert "=== variant" not in p.stdout  # not even the first variant ran
    (line,) = [ln for ln in p.stderr.splitlines() if "CUDA driver" not in ln]
    assert line.startswith("error: --max-registers-variants: no Newton rigid VBD kernel named "
                           "update_duals_joints")


def test_benchmark_variants_name_the_rope_kernels_and_caps_joined_by_plus(monkeypatch):
    import importlib.util

    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))  # its _provenance, as when run

    spec = importlib.util.spec_from_file_location("generate_bench",
                                                  REPO / "benchmarks" / "generate.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.split_variant("none") == (False, "")
    assert bench.split_variant("rope") == (True, "")
    assert bench.split_variant("rope+accumulate_body_body_contacts_per_body=128") == (
        True, "accumulate_body_body_contacts_per_body=128")
    assert bench.split_variant("solve_rigid_body=168,update_duals_joint=96") == (
        False, "solve_rigid_body=168,update_duals_joint=96")
    assert bench.parse_variants("none;rope;rope+solve_rigid_body=168;solve_rigid_body=168") == [
        "none", "rope", "rope+solve_rigid_body=168", "solve_rigid_body=168"]
    for bad in ("rope+", "rope+rope", "rope;rope", "rope+solve_rigid_body=168;"
                "solve_rigid_body=168+rope", "rope+solve_rigid_bodies=168"):
        with pytest.raises(SystemExit) as exc:
            bench.parse_variants(bad)
        assert exc.value.code == 2


@pytest.mark.slow
def test_capped_kernels_give_the_same_episode_bit_for_bit_on_cpu(monkeypatch, restore):
    pytest.importorskip("newton")
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes
    from dlo_data.sim.recipe import load_recipe

    recipe = dataclasses.replace(load_recipe("forwarddlo"), transitions=1)
    got = {}
    for caps in ("", CAPS):
        monkeypatch.setenv(ENV, caps)
        runner = BatchRunner(recipe, 1, "cpu")  # build_world applies the variable
        (rec,) = run_episodes(recipe, 3, [0], runner)
        state = runner.world.state_0
        got[caps] = (rec, np.concatenate([state.body_q.numpy(), state.body_qd.numpy()], axis=1))
    (a, qa), (b, qb) = got[""], got[CAPS]
    kernel = newton_kernels()["accumulate_body_body_contacts_per_body"][0]
    assert kernel.options.get("cuda_max_registers") == 128  # the capped run really was capped
    assert a.states.shape == (2, 70, 3) and np.abs(a.states[1] - a.states[0]).max() > 1e-3
    assert np.array_equal(a.states, b.states)
    for field in ("active", "index", "delta"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert np.array_equal(a.diagnostics["settle_time"], b.diagnostics["settle_time"])
    assert np.array_equal(qa, qb), f"max |d| {np.abs(qa - qb).max():.3e}"
