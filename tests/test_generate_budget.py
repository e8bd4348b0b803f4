"""`dlo-data generate --max-minutes`: no episode starts that would not finish in time, so a run
on a leased GPU ends with its started episodes done (issue 30, item 3), and the last-wave note."""

from __future__ import annotations

import numpy as np
import pytest

from dlo_data.sim import phases
from dlo_data.sim.driver import TimeBudget, run_episodes
from dlo_data.sim.generate import last_wave_note
from dlo_data.sim.recipe import load_recipe


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class _TimedRunner:
    """Each loaded episode is DONE after `frames` frames; every frame costs `dt` seconds."""

    def __init__(self, n_worlds: int, frames: int, clock: _Clock, dt: float, t: int) -> None:
        self.n_worlds, self.frames, self.clock, self.dt, self.t = n_worlds, frames, clock, dt, t
        self._phase = np.full(n_worlds, phases.IDLE, np.int32)
        self._left = np.zeros(n_worlds, np.int64)
        self.started = 0

    def load(self, worlds, episodes):  # noqa: ANN001, ANN201
        for w in worlds:
            self._phase[w], self._left[w] = phases.INIT_SETTLE, self.frames
            self.started += 1

    def park(self, worlds):  # noqa: ANN001, ANN201
        self._phase[worlds] = phases.IDLE

    def run_frames(self, count):  # noqa: ANN001, ANN201
        self.clock.t += self.dt * count
        busy = self._phase == phases.INIT_SETTLE
        self._left[busy] -= count
        self._phase[busy & (self._left <= 0)] = phases.DONE

    def phases(self):  # noqa: ANN201
        return self._phase.copy()

    def steps(self):  # noqa: ANN201
        return np.zeros(self.n_worlds, np.int64)

    def faults(self):  # noqa: ANN201
        return np.zeros(self.n_worlds, np.int64)

    def harvest(self, w):  # noqa: ANN001, ANN201
        from dlo_data.sim.batch import Harvest

        t = self.t
        return Harvest(states=np.zeros((t + 1, 70, 3), np.float32),
                       frames=np.arange(t + 1, dtype=np.int32),
                       settle_frames=np.ones(t, np.int32), timed_out=np.zeros(t, bool),
                       max_motion=np.zeros(t, np.float32),
                       release_pos=np.zeros((t, 2, 3), np.float32),
                       settled_pos=np.zeros((t, 2, 3), np.float32))


def _run(deadline: float | None) -> tuple[list[int], _TimedRunner, TimeBudget | None, float]:
    pytest.importorskip("warp")  # Harvest lives in batch.py
    recipe = load_recipe("quick")
    clock = _Clock()
    runner = _TimedRunner(2, frames=10, clock=clock, dt=1.0, t=recipe.transitions)
    budget = TimeBudget(deadline, clock=clock) if deadline is not None else None
    recs = list(run_episodes(recipe, 0, range(10), runner, poll_frames=1, check=False,
                             budget=budget))
    return [r.episode_id for r in recs], runner, budget, clock.t


def test_no_episode_starts_that_would_end_after_the_deadline() -> None:
    # two worlds, 10-frame episodes at 1 s a frame: waves end at 10, 20, 30 s; a fourth wave
    # would end at 40 s, past the 35 s budget, so it is not started and the run ends at 30 s
    ids, runner, budget, end = _run(35.0)
    assert sorted(ids) == [0, 1, 2, 3, 4, 5]
    assert runner.started == 6 and end <= 35.0
    assert budget is not None and budget.reached
    assert budget.expected_s() == pytest.approx(10.0, rel=0.15)


def test_without_a_budget_every_episode_runs() -> None:
    ids, runner, _, end = _run(None)
    assert sorted(ids) == list(range(10)) and end == pytest.approx(50.0, abs=1.0)


def test_a_generous_budget_changes_nothing() -> None:
    ids, _, budget, _ = _run(1e6)
    assert sorted(ids) == list(range(10)) and budget is not None and not budget.reached


def test_the_first_wave_always_starts() -> None:
    # before any episode finished nothing is known about its length: the first wave runs even
    # when the budget is shorter than an episode, and nothing after it starts
    ids, runner, budget, _ = _run(5.0)
    assert sorted(ids) == [0, 1] and runner.started == 2 and budget.reached


def test_last_wave_note() -> None:
    assert last_wave_note(4096, 2048) is None  # full waves
    assert last_wave_note(2000, 2048) is None  # one wave: nothing to fill
    assert last_wave_note(4600, 2048) is not None  # 3 waves, 1,544 idle in the last
    line = last_wave_note(5000, 2048)
    assert "1,144 worlds idle" in line and "--episodes 6,144" in line and "--max-minutes" in line
    assert last_wave_note(6000, 2048) is None  # 144 idle: under a quarter


def test_the_estimate_is_a_high_quantile_of_the_lengths() -> None:
    # the run ends when its slowest started episode does: a median would start episodes that
    # overrun the budget whenever lengths spread (settle times do)
    budget = TimeBudget(100.0, clock=_Clock())
    for frames in [10] * 18 + [30, 40]:
        budget.finished(frames)
    budget.polled(10, 10.0)  # 1 s a frame
    assert budget.expected_s() == pytest.approx(np.quantile([10] * 18 + [30, 40], 0.95))
    assert budget.expected_s() > 30.0
