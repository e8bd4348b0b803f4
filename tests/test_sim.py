"""Newton VBD generation on CPU, small: the physics does what the recipe says.

A user's story: generate a few `quick` episodes, then check what they would check. The grasped
segment rests near its commanded target (median under 3 mm; the rope relaxes after release, so
the stated per-grasp tolerance is 15 mm), neighbours stay 0.01 m apart within 2 %, the settled
rope lies on the table (segment centres at the radius, 5 mm), nothing still moves at record time,
the dataset validates, and a run killed with SIGKILL then `--resume`d equals an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dlo_data.errors import RecipeError
from dlo_data.sim.recipe import load_recipe, with_overrides

REPO = Path(__file__).resolve().parents[1]
N_EPISODES = 3
GRASP_MEDIAN_TOL = 0.003  # m
GRASP_MAX_TOL = 0.015  # m: post-release drift, tail 10-24 mm (docs/findings.md, 'Release drift')


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("WARP_CACHE_PATH", str(REPO / ".cache" / "warp"))
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# -- recipes (fast) --------------------------------------------------------------------------
def test_forwarddlo_recipe_holds_table_one():
    r = load_recipe("forwarddlo")
    assert (r.rope.segments, r.rope.segment_length, r.rope.radius) == (70, 0.01, 0.005)
    assert r.rope.stiffness == 0.005 and r.rope.friction == 0.8
    assert (r.episodes, r.transitions) == (43200, 56)
    a = r.actions
    assert (a.p_left, a.p_right, a.p_both) == (0.4, 0.4, 0.2)
    assert (a.delta_min, a.delta_max, a.min_bimanual_gap) == (0.005, 0.030, 10)
    # both readings of "stiffness 0.005" are expressible; EI is the recorded decision
    assert r.rope.bend_stiffness_convention == "rigidity_EI"
    assert r.rope.bend_stiffness_per_joint == pytest.approx(0.5)
    import dataclasses

    lit = dataclasses.replace(r.rope, bend_stiffness_convention="per_joint")
    assert lit.bend_stiffness_per_joint == pytest.approx(0.005)


def test_quick_recipe_shares_the_physics():
    q, f = load_recipe("quick"), load_recipe("forwarddlo")
    assert (q.rope, q.solver, q.grasp, q.settle, q.actions) == (
        f.rope, f.solver, f.grasp, f.settle, f.actions)
    assert q.episodes * q.transitions <= 12


def test_bad_recipe_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[rope]\nsegmants = 70\n')
    with pytest.raises(RecipeError, match="bad.toml.*segmants"):
        load_recipe(str(bad))
    bad.write_text('[rope]\nbend_stiffness_convention = "EI"\n')
    with pytest.raises(RecipeError, match="bend_stiffness_convention"):
        load_recipe(str(bad))
    with pytest.raises(RecipeError, match="shipped recipes"):
        load_recipe("no-such-recipe")


def test_overrides_are_checked_like_a_recipe_file():
    base = load_recipe("forwarddlo")
    r = with_overrides(base, ["solver.broad_phase=nxn", "solver.iterations=6",
                              "initial_shape.center_jitter=0.02"])
    assert (r.solver.broad_phase, r.solver.iterations, r.shape.center_jitter) == ("nxn", 6, 0.02)
    assert r.rope == base.rope and base.solver.broad_phase != "nxn"
    with pytest.raises(RecipeError, match="substeps must be even"):
        with_overrides(base, ["solver.substeps=7"])
    with pytest.raises(RecipeError, match="must be an integer"):
        with_overrides(base, ["solver.iterations=2.5"])
    with pytest.raises(RecipeError, match="unknown keys"):
        with_overrides(base, ["solver.itterations=5"])
    with pytest.raises(RecipeError, match="SECTION.KEY=VALUE"):
        with_overrides(base, ["iterations=5"])


def test_closed_form_rod_frames_match_newton():
    newton = pytest.importorskip("newton")
    from dlo_data.actions import ShapeLaw, sample_initial_shape
    from dlo_data.sim.frames import rope_poses

    rng = np.random.default_rng(5)
    for _ in range(5):
        nodes = sample_initial_shape(rng, ShapeLaw())
        ours = rope_poses(nodes)[:, 3:]
        ref = np.asarray(newton.Rod(nodes.astype(np.float32), radius=0.005,
                                    rest_straight=True).quaternions)
        sign = np.sign((ours * ref).sum(axis=1, keepdims=True))
        np.testing.assert_allclose(ours, sign * ref, atol=1e-5)


# -- physics (slow, a few CPU episodes shared by the tests below) ------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    pytest.importorskip("newton")
    from dlo_data.sim.generate import generate_dataset

    out = tmp_path_factory.mktemp("gen") / "quick"
    s = generate_dataset(load_recipe("quick"), out, episodes=N_EPISODES, seed=0, device="cpu",
                         worlds=N_EPISODES, progress=False)
    assert s.episodes_done == N_EPISODES and not s.interrupted
    return out


@pytest.fixture(scope="module")
def episodes(dataset):
    from dlo_data import open_dataset

    ds = open_dataset(dataset)
    return [ds.episode(int(e)) for e in sorted(ds.episode_ids.tolist())]


@pytest.mark.slow
def test_grasped_segment_rests_near_its_target(episodes):
    err = np.concatenate([e.diagnostics[f"{h}_target_error"] for e in episodes
                          for h in ("left", "right")])
    active = np.concatenate([e.active[:, h] for e in episodes for h in (0, 1)])
    assert np.isfinite(err[active]).all() and np.isnan(err[~active]).all()
    err = err[active]
    print(f"\ngrasp target error over {err.size} grasps: median {np.median(err) * 1e3:.2f} mm, "
          f"max {err.max() * 1e3:.2f} mm")
    assert np.median(err) < GRASP_MEDIAN_TOL
    assert err.max() < GRASP_MAX_TOL
    # at release the segment sits exactly at its commanded target (kinematic grasp)
    for e in episodes:
        for h, hand in enumerate(("left", "right")):
            act = e.active[:, h]
            p0 = e.states[:-1][np.arange(e.n_transitions), e.index[:, h].astype(int)]
            target = p0[:, :2] + e.delta[:, h]
            rel = e.diagnostics[f"{hand}_release_pos"][act, :2]
            np.testing.assert_allclose(rel, target[act], atol=2e-4)


@pytest.mark.slow
def test_neighbour_spacing_within_2_percent(episodes):
    sp = np.concatenate([np.linalg.norm(np.diff(e.states, axis=1), axis=-1).ravel()
                         for e in episodes])
    print(f"\nneighbour spacing {sp.min() * 1e3:.3f} .. {sp.max() * 1e3:.3f} mm")
    assert np.abs(sp - 0.01).max() < 0.02 * 0.01


@pytest.mark.slow
def test_settled_rope_rests_on_the_table(episodes):
    z = np.concatenate([e.states[:, :, 2].ravel() for e in episodes])
    r = 0.005
    print(f"\nsegment z: min {z.min() * 1e3:.3f} mm, median {np.median(z) * 1e3:.3f} mm, "
          f"share within 0.5 mm of r {np.mean(np.abs(z - r) < 5e-4):.3f}")
    assert z.min() > r - 5e-4  # nothing sinks into the table
    assert abs(np.median(z) - r) < 2e-4
    assert np.mean(np.abs(z - r) < 5e-4) > 0.9  # the rest lies on rope crossings


@pytest.mark.slow
def test_nothing_moves_at_record_time(episodes):
    thr = load_recipe("quick").settle.motion_threshold
    for e in episodes:
        m, out = e.diagnostics["max_motion"], e.diagnostics["settle_timed_out"].astype(bool)
        assert (m[~out] < thr).all()
        st = e.diagnostics["settle_time"]
        assert (st > 0).all()
        assert (np.diff(e.timestamps) > 0).all()
    st = np.concatenate([e.diagnostics["settle_time"] for e in episodes])
    print(f"\nsettle time median {np.median(st):.2f} s, max {st.max():.2f} s")


@pytest.mark.slow
def test_generated_dataset_validates_and_records_its_recipe(dataset):
    from dlo_data.store.manifest import load_manifest
    from dlo_data.validate import validate_dataset

    report = validate_dataset(dataset)
    assert report.ok, [str(v) for v in report.violations[:5]]
    src = load_manifest(dataset).source
    assert src["recipe_name"] == "quick" and src["seed"] == 0
    assert src["bend_stiffness_convention"] == "rigidity_EI"
    assert src["recipe"]["rope"]["bend_stiffness_per_joint"] == pytest.approx(0.5)
    # path-free: the producer's folders stay on the producer's machine
    assert "/" not in src["recipe_file"] and "/" not in src["recipe"]["source_path"]
    assert src["recipe_sha256"] == load_recipe("quick").sha256()
    assert src["recipe"]["solver"]["path"] == "newton"


def test_recipe_hash_follows_the_physics_not_the_file():
    q = load_recipe("quick")
    assert q.sha256() == load_recipe(str(q.source_path)).sha256()
    assert q.sha256() != with_overrides(q, ["solver.path=fused"]).sha256()
    assert q.sha256() != with_overrides(q, ["rope.friction=0.5"]).sha256()


@pytest.mark.slow
def test_sigkill_then_resume_equals_uninterrupted_run(dataset, tmp_path):
    from dlo_data import open_dataset
    from dlo_data.validate import validate_dataset

    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "dlo_data.cli", "generate", "--recipe", "quick", "--out",
           str(out), "--episodes", str(N_EPISODES), "--seed", "0", "--worlds", "1",
           "--commit-every", "0"]
    proc = subprocess.Popen(cmd, env=_env(), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    manifest = out / "manifest.json"
    deadline = time.monotonic() + 900
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if manifest.exists() and json.loads(manifest.read_text())["episodes"]["id"]:
                break
            time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    first = open_dataset(out).episode_ids.tolist()
    assert 1 <= len(first) < N_EPISODES, "the kill should land mid-run"
    done = subprocess.run(cmd + ["--resume"], env=_env(), cwd=REPO, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "already committed" in done.stdout and "dlo-data info" in done.stdout
    assert validate_dataset(out).ok
    a, b = open_dataset(dataset), open_dataset(out)
    assert sorted(b.episode_ids.tolist()) == list(range(N_EPISODES))  # no gap, no duplicate
    worst = 0.0
    for e in range(N_EPISODES):
        ea, eb = a.episode(e), b.episode(e)
        np.testing.assert_array_equal(ea.active, eb.active)
        np.testing.assert_array_equal(ea.index, eb.index)
        np.testing.assert_array_equal(ea.delta, eb.delta)
        worst = max(worst, float(np.abs(ea.states - eb.states).max()))
    print(f"\nresumed vs uninterrupted: largest state difference {worst * 1e3:.4f} mm")
    assert worst < 1e-3  # same device: same physics up to float round-off


@pytest.mark.slow
def test_a_failing_world_is_regenerated_from_recorded_sub_seeds():
    """Health limits that every attempt breaks: each failure is reported with its sub-seed, the
    episode is retried with the next attempt, and past the limit the run stops with an error."""
    pytest.importorskip("newton")
    import dataclasses

    from dlo_data.errors import RegenerationLimitError
    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes

    r = load_recipe("quick")
    r = dataclasses.replace(r, transitions=1,
                            health=dataclasses.replace(r.health, min_z=1.0, max_regenerations=2))
    events = []
    runner = BatchRunner(r, 1, "cpu")
    with pytest.raises(RegenerationLimitError, match="episode 5.*failed 3 times"):
        list(run_episodes(r, 0, [5], runner, on_event=lambda n, d: events.append((n, d))))
    assert [d["attempt"] for _, d in events] == [1, 2]
    assert [d["sub_seed"] for _, d in events] == [[0, 5, 1], [0, 5, 2]]
    assert all(n == "regenerated" and "below the table" in d["reason"] for n, d in events)
