"""One generation driver (issue 32): the runner interface `run_episodes` needs, the phase and
fault codes defined once, the runner built in one place, and the writer's commit policy and
manifest owned by the writer (set through its API, never mutated from outside the store)."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import numpy as np
import pytest

import dlo_data
from dlo_data import DatasetWriter
from dlo_data.sim import phases
from dlo_data.sim.driver import EpisodeRunner, run_episodes
from dlo_data.sim.recipe import load_recipe
from dlo_data.store.manifest import load_manifest
from dlo_data.synthetic import random_episode

PKG = Path(dlo_data.__file__).parent


# -- phase and fault codes ---------------------------------------------------------------------
def test_the_kernels_and_the_host_read_the_same_phase_and_fault_codes() -> None:
    pytest.importorskip("warp")
    from dlo_data.sim import batch, kernels

    for name, code in {**phases.PHASES, **phases.FAULTS}.items():
        assert int(getattr(kernels, name)) == code, name
    for name, code in phases.PHASES.items():
        assert getattr(batch, name) == code, name
    assert sorted(phases.PHASES.values()) == list(range(6))  # distinct, as the kernels branch
    bits = sorted(phases.FAULTS.values())
    assert all(b & (b - 1) == 0 for b in bits) and len(set(bits)) == len(bits)  # one bit each
    assert sorted(phases.FAULT_NAMES) == bits  # every fault bit has its words
    assert phases.fault_text(phases.FAULT_FAR | phases.FAULT_JUMP) == (
        "segment far outside the workspace, segment jumped (explosion)")


def test_the_codes_are_defined_in_phases_only() -> None:
    """A second table of the codes (as kernels.py and batch.py had) could drift silently."""
    defs = re.compile(r"^(IDLE|INIT_SETTLE|MANIP|SETTLE|DONE|FAILED|FAULT_[A-Z]+)\s*(,.*)?=\s*"
                      r"(range\(|wp\.constant\(\d|\d|\{)", re.M)
    found = sorted(str(p.relative_to(PKG)) for p in (PKG / "sim").glob("*.py")
                   if defs.search(p.read_text()))
    assert found == ["sim/phases.py"], found


# -- the runner interface ----------------------------------------------------------------------
def test_batch_runner_is_an_episode_runner() -> None:
    pytest.importorskip("warp")
    from dlo_data.sim.batch import BatchRunner

    members = [n for n in vars(EpisodeRunner) if not n.startswith("_")]
    assert set(members) >= {"load", "park", "run_frames", "phases", "steps", "faults",
                            "harvest"}
    for name in members:
        want = inspect.signature(getattr(EpisodeRunner, name)).parameters
        got = inspect.signature(getattr(BatchRunner, name)).parameters
        assert list(got)[: len(want)] == list(want), name
    assert "n_worlds" in inspect.get_annotations(EpisodeRunner)


class _ScriptedRunner:
    """An `EpisodeRunner` and nothing more: each world finishes its episode after one frame,
    recording the loaded poses at every step; world 0's first episode fails once."""

    def __init__(self, n_worlds: int, t: int, n: int) -> None:
        self.n_worlds, self.t, self.n = n_worlds, t, n
        self._phase = np.full(n_worlds, phases.IDLE, np.int32)
        self._poses: dict[int, np.ndarray] = {}
        self.failed_once = False

    def load(self, worlds, episodes):  # noqa: ANN001, ANN201
        for w, ep in zip(worlds, episodes):
            self._phase[w] = phases.INIT_SETTLE
            self._poses[w] = ep.poses[:, :3].astype(np.float32)

    def park(self, worlds):  # noqa: ANN001, ANN201
        self._phase[worlds] = phases.IDLE

    def run_frames(self, count):  # noqa: ANN001, ANN201
        busy = self._phase == phases.INIT_SETTLE
        self._phase[busy] = phases.DONE
        if busy[0] and not self.failed_once:
            self._phase[0], self.failed_once = phases.FAILED, True

    def phases(self):  # noqa: ANN201
        return self._phase.copy()

    def steps(self):  # noqa: ANN201
        return np.where(self._phase == phases.DONE, self.t, 0)

    def faults(self):  # noqa: ANN201
        return np.where(self._phase == phases.FAILED, phases.FAULT_JUMP, 0)

    def harvest(self, w):  # noqa: ANN001, ANN201
        from dlo_data.sim.batch import Harvest

        t, s = self.t, self._poses[w]
        return Harvest(states=np.repeat(s[None], t + 1, 0), frames=np.arange(t + 1, dtype=np.int32),
                       settle_frames=np.ones(t, np.int32), timed_out=np.zeros(t, bool),
                       max_motion=np.zeros(t, np.float32),
                       release_pos=np.zeros((t, 2, 3), np.float32),
                       settled_pos=np.zeros((t, 2, 3), np.float32))


def test_run_episodes_needs_only_the_runner_interface() -> None:
    pytest.importorskip("warp")  # Harvest lives in batch.py, next to the device runner
    recipe = load_recipe("quick")
    runner = _ScriptedRunner(2, recipe.transitions, recipe.rope.segments)
    assert isinstance(runner, EpisodeRunner)
    events: list[tuple[str, dict]] = []
    recs = list(run_episodes(recipe, 0, range(3), runner, check=False,
                             on_event=lambda n, d: events.append((n, d))))
    assert sorted(r.episode_id for r in recs) == [0, 1, 2]
    assert [(n, d["episode"], d["attempt"], d["reason"]) for n, d in events] == [
        ("regenerated", 0, 1, "segment jumped (explosion)")]
    assert all(r.states.shape == (recipe.transitions + 1, recipe.rope.segments, 3) for r in recs)


def test_the_runner_is_built_in_one_place() -> None:
    built = sorted(str(p.relative_to(PKG)) for p in PKG.rglob("*.py")
                   if "BatchRunner(" in p.read_text())
    # driver.make_runner: generate, Ray and resimulate (a stored run's worlds) all go through it
    assert built == ["sim/driver.py"], built


# -- the writer's commit policy and manifest ---------------------------------------------------
def test_explicit_commits_come_only_from_the_caller(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}, commit="explicit",
                       target_shard_bytes=1, commit_interval_s=3600) as w:
        for e in range(3):
            w.add(random_episode(e, t=6))
        assert w.committed_shards == 0 and w.commit_due()  # over a shard's worth: due, not done
        w.commit()
        assert w.committed_shards == 1 and not w.commit_due()
    assert len(load_manifest(root).shards) == 1
    with DatasetWriter(tmp_path / "auto", source={"kind": "test"}, target_shard_bytes=1) as w:
        for e in range(3):
            w.add(random_episode(e, t=6))
        assert w.committed_shards == 3  # auto: the same policy, applied inside add
    with pytest.raises(ValueError, match="commit mode 'later': one of auto, explicit"):
        DatasetWriter(tmp_path / "bad", commit="later")  # type: ignore[arg-type]


def test_explicit_mode_is_due_on_the_clock_since_the_last_commit(tmp_path: Path) -> None:
    with DatasetWriter(tmp_path / "ds", source={"kind": "test"}, commit="explicit",
                       commit_interval_s=0.0) as w:
        assert w.commit_due()  # nothing buffered, but events may wait to be saved
        w.record_event("skipped_recording", detail={"recording": "a"}, meaning="why it was")
        w.commit()
    ev = load_manifest(tmp_path / "ds").events["skipped_recording"]
    assert ev == {"count": 1, "details": [{"recording": "a"}], "meaning": "why it was"}


def test_a_commit_budget_caps_the_buffer_at_what_a_commit_writes_in_it(tmp_path: Path) -> None:
    from dlo_data.store import writer as writer_module

    with DatasetWriter(tmp_path / "ds", source={"kind": "test"}, commit_budget_s=1e-9,
                       commit_interval_s=3600) as w:
        assert w._budget_rows == writer_module.FIRST_COMMIT_ROWS
        w.add(random_episode(0, t=6))
        w.commit()  # timed: a tiny budget shrinks the cap to its floor
        assert w._budget_rows == writer_module.MIN_COMMIT_ROWS


def test_producer_fields_go_through_the_writer(tmp_path: Path) -> None:
    with DatasetWriter(tmp_path / "ds", source={"kind": "test"}, producer={"worlds": None}) as w:
        w.set_producer(worlds=4, newton="1.8")
        with pytest.raises(ValueError, match=r"\['version'\] are set by the writer"):
            w.set_producer(version="0")
    p = load_manifest(tmp_path / "ds").producer
    assert p["worlds"] == 4 and p["newton"] == "1.8" and p["tool"] == "dlo-data"


def test_nothing_outside_the_store_mutates_a_writers_manifest() -> None:
    mutate = re.compile(r"\.manifest\.(producer|source|rules|events|episode_meta|stats|extra|"
                        r"shards|episodes)(\[[^\]]*\]|\.\w+)*(\s*[+\-]?=[^=]|\.(append|update|"
                        r"setdefault|pop|clear|extend)\()")
    found = sorted(f"{p.relative_to(PKG)}: {line.strip()}" for p in PKG.rglob("*.py")
                   if p.parent.name != "store" for line in p.read_text().splitlines()
                   if mutate.search(line))
    assert found == [], found


def test_ray_only_options_without_ray_are_refused(tmp_path: Path) -> None:
    import subprocess
    import sys

    out = tmp_path / "ds"
    for opt in (["--actors", "2"], ["--unit-episodes", "4"]):
        p = subprocess.run([sys.executable, "-m", "dlo_data.cli", "generate", "--out", str(out),
                            "--episodes", "1", *opt], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, p.stderr
        assert "--actors and --unit-episodes apply with --ray only" in p.stderr
        assert "Traceback" not in p.stderr and not out.exists()
