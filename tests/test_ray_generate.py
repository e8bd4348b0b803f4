"""Generation on a local Ray instance (2 CPUs): equal to one process, survives a killed worker,
and a killed driver resumes with no duplicate and no missing episode."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import ray

from dlo_data import open_dataset
from dlo_data.validate import validate_dataset

pytestmark = pytest.mark.slow
RECIPE = "quick"
N_EPISODES = 4


@pytest.fixture(scope="module")
def ray_local():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def single_process(tmp_path_factory) -> Path:
    """The same recipe and seed generated in one process, the reference."""
    from dlo_data.sim.driver import make_runner, run_episodes
    from dlo_data.sim.recipe import load_recipe
    from dlo_data.store.writer import DatasetWriter

    out = tmp_path_factory.mktemp("single") / "ds"
    recipe = load_recipe(RECIPE)
    runner = make_runner(recipe, 2, "cpu")
    with DatasetWriter(out, source={"kind": "sim", "recipe_name": recipe.name, "seed": 0},
                       rules=recipe.rules()) as w:
        for rec in run_episodes(recipe, 0, range(N_EPISODES), runner):
            w.add(rec)
    return out


def _assert_same(a: Path, b: Path, *, exact_states: bool) -> None:
    da, db = open_dataset(a), open_dataset(b)
    assert sorted(da.episode_ids.tolist()) == sorted(db.episode_ids.tolist())
    for e in da.episode_ids.tolist():
        ea, eb = da.episode(e), db.episode(e)
        np.testing.assert_array_equal(ea.active, eb.active)
        np.testing.assert_array_equal(ea.index, eb.index)
        np.testing.assert_array_equal(ea.delta, eb.delta)
        np.testing.assert_array_equal(ea.states[0], eb.states[0])  # initial shape: exact
        if exact_states:
            np.testing.assert_array_equal(ea.states, eb.states)
        else:
            np.testing.assert_allclose(ea.states, eb.states, atol=2e-3)


def test_ray_generation_equals_single_process(ray_local, single_process, tmp_path):
    from dlo_data.distributed.ray_generate import generate_on_ray

    out = tmp_path / "ray"
    s = generate_on_ray(RECIPE, str(out), episodes=N_EPISODES, seed=0, worlds=1, progress=False)
    # the default unit: 4 rounds of 1 world, capped at each of the 2 actors' share of 4 episodes
    assert s.units == 2 and s.workers == 2
    assert s.episodes_written == N_EPISODES and s.duplicates_dropped == 0
    assert validate_dataset(out).ok
    _assert_same(single_process, out, exact_states=True)


def test_gpu_request_on_a_cluster_without_gpus_fails_at_once(ray_local, tmp_path):
    from dlo_data.distributed.ray_generate import generate_on_ray
    from dlo_data.errors import DloDataError

    if ray_local.cluster_resources().get("GPU", 0) > 0:
        pytest.skip("this machine's Ray sees a GPU")
    t0 = time.perf_counter()
    with pytest.raises(DloDataError, match="has no GPU"):
        generate_on_ray(RECIPE, str(tmp_path / "ds"), episodes=2, worlds=2, device="cuda",
                        address="local", progress=False)
    assert time.perf_counter() - t0 < 30  # refused, not left waiting for a GPU
    assert not (tmp_path / "ds" / "manifest.json").exists()


def test_killed_worker_is_retried(ray_local, single_process, tmp_path):
    from dlo_data.distributed.ray_generate import _actors_alive, generate_on_ray

    killed: list[int] = []
    alive_after_kill: list[int | None] = []

    def kill_one(result, pool):
        if not killed:
            assert _actors_alive(ray, pool) == len(pool)  # what the progress bar shows
            pid = ray.get(pool[-1].pid.remote())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            end = time.monotonic() + 5.0  # death is seen in ms; the restart takes seconds
            while time.monotonic() < end and not alive_after_kill:
                n = _actors_alive(ray, pool)
                if n is not None and n < len(pool):
                    alive_after_kill.append(n)
                time.sleep(0.01)

    out = tmp_path / "ray-kill"
    s = generate_on_ray(RECIPE, str(out), episodes=N_EPISODES, seed=0, worlds=1, unit_size=1,
                        progress=False, on_unit_done=kill_one)
    assert killed and alive_after_kill  # the bar saw the killed worker missing
    assert s.episodes_written == N_EPISODES
    report = validate_dataset(out)
    assert report.ok, [str(v) for v in report.errors]
    _assert_same(single_process, out, exact_states=True)


_DRIVER = textwrap.dedent(
    """
    import sys
    from dlo_data.distributed.ray_generate import generate_on_ray
    generate_on_ray("quick", sys.argv[1], episodes=int(sys.argv[2]), seed=0, worlds=1,
                    unit_size=1, resume="--resume" in sys.argv, progress=False,
                    address="local")
    """
)


def test_driver_killed_then_resumed(single_process, tmp_path):
    out = tmp_path / "ray-resume"
    env = dict(os.environ, RAY_ADDRESS="")
    proc = subprocess.Popen([sys.executable, "-c", _DRIVER, str(out), str(N_EPISODES)], env=env)
    deadline = time.time() + 600
    manifest = out / "manifest.json"
    while time.time() < deadline:
        if manifest.exists() and json.loads(manifest.read_text())["totals"]["episodes"] >= 1:
            break  # at least one unit committed: kill the driver mid-run
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = open_dataset(out).n_episodes
    subprocess.run([sys.executable, "-c", _DRIVER, str(out), str(N_EPISODES), "--resume"],
                   env=env, check=True, timeout=900)
    ds = open_dataset(out)
    assert ds.n_episodes == N_EPISODES and done_before <= N_EPISODES
    assert sorted(ds.episode_ids.tolist()) == list(range(N_EPISODES))
    assert validate_dataset(out).ok
    _assert_same(single_process, out, exact_states=True)


def test_ray_applies_recipe_overrides_and_records_its_worlds(ray_local, tmp_path):
    """--solver-path and other overrides reach the actors: the Ray dataset equals a local run
    of the overridden recipe, and both manifests name the same recipe and the worlds used."""
    from dlo_data.distributed.ray_generate import generate_on_ray
    from dlo_data.sim.driver import make_runner, run_episodes
    from dlo_data.sim.recipe import load_recipe, with_overrides
    from dlo_data.store.manifest import load_manifest
    from dlo_data.store.writer import DatasetWriter

    overrides = ["rope.friction=0.3"]  # physics the actors must simulate, not the file's 0.8
    recipe = with_overrides(load_recipe(RECIPE), overrides)
    local = tmp_path / "local"
    with DatasetWriter(local, source={"kind": "sim"}, rules=recipe.rules()) as w:
        for rec in run_episodes(recipe, 0, range(2), make_runner(recipe, 1, "cpu")):
            w.add(rec)
    out = tmp_path / "ray"
    generate_on_ray(RECIPE, str(out), episodes=2, seed=0, worlds=1, progress=False,
                    overrides=overrides)
    _assert_same(local, out, exact_states=True)
    m = load_manifest(out)
    assert m.source["recipe"] == recipe.to_dict()
    assert m.source["recipe"]["rope"]["friction"] == 0.3
    assert m.producer["worlds"] == 1


# How a run was scheduled, not what it made: Ray's producer adds these, and timestamps differ.
SCHEDULING = {"created", "updated"}
RAY_PRODUCER = {"mode", "actors"}


def test_ray_writes_the_local_manifest(ray_local, tmp_path):
    """One generation driver: the same recipe (a Recipe object, --solver-path included) and
    options give the same manifest on Ray as locally - source, rules, producer (device, worlds
    batched, Newton and Warp versions), episode index, shard checksums, statistics, events -
    but for its timestamps and Ray's own `mode` and `actors`."""
    from dlo_data.distributed.ray_generate import generate_on_ray
    from dlo_data.sim.generate import generate_dataset
    from dlo_data.sim.recipe import load_recipe, with_overrides
    from dlo_data.store.manifest import load_manifest

    recipe = with_overrides(load_recipe(RECIPE), ["solver.path=fused"])
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    generate_dataset(recipe, local, episodes=2, seed=3, worlds=2, progress=False,
                     commit_interval_s=3600)
    generate_on_ray(load_recipe(RECIPE), str(on_ray), episodes=2, seed=3, worlds=2, actors=1,
                    progress=False, solver_path="fused", commit_interval_s=3600)
    a, b = load_manifest(local).to_dict(), load_manifest(on_ray).to_dict()
    assert {k: b["producer"].pop(k) for k in RAY_PRODUCER} == {"mode": "ray", "actors": 1}
    for k in SCHEDULING:
        a.pop(k), b.pop(k)
    assert a["producer"]["worlds"] == 2 and a["producer"]["newton"]
    assert a["source"]["recipe"]["solver"]["path"] == "fused"
    assert a == b
