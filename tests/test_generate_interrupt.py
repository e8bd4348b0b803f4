"""Ctrl-C on `dlo-data generate`: a user's story.

A run on a long batch is stopped with Ctrl-C. Within seconds it exits 130, every finished
episode is committed and readable, and it prints what it kept and the exact command that goes
on; that command finishes the run. A Ctrl-C before any episode finished leaves nothing behind
(no empty dataset that blocks the rerun). The stop is asked between frames (not only between
polls or episodes), and when the loop cannot stop (a long compile, a stuck device call, a
second Ctrl-C) a watchdog commits and ends the process anyway.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("WARP_CACHE_PATH", str(REPO / ".cache" / "warp"))
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# -- the driver asks between frames (fast, no Newton) ---------------------------------------
class _FakeRunner:
    """Worlds that never finish: counts the frames it was asked to run."""

    def __init__(self, n_worlds: int) -> None:
        self.n_worlds = n_worlds
        self.frames = 0

    def load(self, worlds, loads) -> None:  # noqa: ANN001 - the BatchRunner interface
        pass

    def park(self, worlds) -> None:  # noqa: ANN001
        pass

    def run_frames(self, count: int) -> None:
        self.frames += count

    def phases(self) -> np.ndarray:
        from dlo_data.sim.batch import MANIP

        return np.full(self.n_worlds, MANIP, dtype=np.int32)


def test_a_stop_request_is_seen_between_frames_not_after_a_whole_poll():
    from dlo_data.sim.driver import run_episodes
    from dlo_data.sim.recipe import load_recipe

    runner = _FakeRunner(2)
    asked = {"n": 0}

    def stop() -> bool:
        asked["n"] += 1
        return runner.frames >= 3

    out = list(run_episodes(load_recipe("quick"), 0, [0, 1], runner, poll_frames=20,
                            stop=stop))
    assert out == [] and runner.frames == 3  # a whole poll would have run 20


def test_a_slow_poll_is_cut_to_about_a_second(monkeypatch):
    """On a GPU frames are queued without waiting: a stop waits for the queued ones, so a poll
    that takes long gets fewer frames."""
    import dlo_data.sim.driver as driver
    from dlo_data.sim.recipe import load_recipe

    monkeypatch.setattr(driver, "MAX_POLL_S", 0.05)
    runner = _FakeRunner(1)
    polls: list[int] = []
    slow = runner.phases

    def phases() -> np.ndarray:
        time.sleep(0.01 * (runner.frames - sum(polls)))  # 10 ms a queued frame
        polls.append(runner.frames - sum(polls))
        return slow()

    runner.phases = phases  # type: ignore[method-assign]
    list(driver.run_episodes(load_recipe("quick"), 0, [0], runner, poll_frames=40,
                             stop=lambda: len(polls) >= 4))
    assert polls[0] == 40 and polls[-1] <= 6, polls


# -- the watchdog (fast, a plain subprocess) -------------------------------------------------
WATCHDOG = textwrap.dedent("""
    import sys, time
    from dlo_data.sim.interrupt import StopSignals

    def on_force(signum):
        print(f"forced by {signum}", flush=True)

    with StopSignals(on_force, grace_s=float(sys.argv[2])) as stops:
        stops.phase = sys.argv[1]
        print("ready", flush=True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:  # a loop that never asks: the watchdog must act
            sum(range(1000))
    print("not forced", flush=True)
""")


@pytest.mark.parametrize("phase, grace, within", [("setup", 30.0, 3.0),
                                                   ("simulating", 1.0, 4.0)])
def test_the_watchdog_ends_a_run_that_cannot_stop(phase, grace, within, tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", WATCHDOG, phase, str(grace)], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    took = time.monotonic() - t0
    assert proc.returncode == 130, err
    assert "forced by 2" in out and "not forced" not in out and "Traceback" not in err
    assert took < within


def test_a_second_ctrl_c_forces_at_once():
    proc = subprocess.Popen([sys.executable, "-c", WATCHDOG, "simulating", "30"], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGINT)
    time.sleep(0.5)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "forced by 2" in out
    assert time.monotonic() - t0 < 3.0
    assert "Ctrl-C again" in err  # the first one said how to force


def test_sigterm_exits_143():
    proc = subprocess.Popen([sys.executable, "-c", WATCHDOG, "setup", "30"], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 143 and "forced by 15" in out


# -- the real command on the quick recipe (slow) ---------------------------------------------
def _start(out: Path, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "dlo_data.cli", "generate", "--recipe", "quick", "--out",
           str(out), "--episodes", "3", "--seed", "0", "--worlds", "1", *extra]
    return subprocess.Popen(cmd, env=_env(), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(proc: subprocess.Popen, text: str, timeout: float = 900) -> str:
    """Read stderr (tqdm writes \\r-separated updates) until `text` shows."""
    seen = ""
    deadline = time.monotonic() + timeout
    fd = proc.stderr.fileno()
    os.set_blocking(fd, False)
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            chunk = os.read(fd, 65536).decode(errors="replace")
        except BlockingIOError:
            chunk = ""
        seen += chunk
        if text in seen:
            return seen
        time.sleep(0.05)
    raise AssertionError(f"{text!r} never showed; stderr: {seen[-2000:]}")


def _finish(proc: subprocess.Popen, timeout: float) -> tuple[str, str, float]:
    t0 = time.monotonic()
    os.set_blocking(proc.stderr.fileno(), True)
    out, err = proc.communicate(timeout=timeout)
    return out, err, time.monotonic() - t0


@pytest.mark.slow
def test_ctrl_c_commits_the_finished_episodes_and_prints_the_resume_command(tmp_path):
    pytest.importorskip("newton")
    from dlo_data import open_dataset
    from dlo_data.validate import validate_dataset

    out = tmp_path / "run"
    proc = _start(out)  # default --commit-every 60: the finished episode is only buffered
    _wait_for(proc, "1/3")
    assert not json.loads((out / "manifest.json").read_text())["episodes"]["id"]
    proc.send_signal(signal.SIGINT)
    stdout, err, took = _finish(proc, 60)
    assert proc.returncode == 130, err[-2000:]
    assert took < 10, f"took {took:.1f} s to stop"
    assert "Traceback" not in err
    kept = open_dataset(out).episode_ids.tolist()
    assert 1 <= len(kept) < 3
    assert f"{len(kept)} of 3 episodes committed" in err
    assert validate_dataset(out).ok
    line = next(x for x in err.splitlines() if x.startswith("continue with: "))
    again = shlex.split(line.removeprefix("continue with: "))
    assert again[:2] == ["dlo-data", "generate"] and "--resume" in again
    done = subprocess.run([sys.executable, "-m", "dlo_data.cli", *again[1:]], env=_env(),
                          cwd=REPO, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    assert sorted(open_dataset(out).episode_ids.tolist()) == [0, 1, 2]


@pytest.mark.slow
def test_ctrl_c_before_any_episode_leaves_nothing_behind(tmp_path):
    pytest.importorskip("newton")
    out = tmp_path / "run"
    proc = _start(out)
    _wait_for(proc, "building worlds")  # the writer has made the folder by then
    proc.send_signal(signal.SIGINT)
    _, err, took = _finish(proc, 60)
    assert proc.returncode == 130, err[-2000:]
    assert took < 10 and "Traceback" not in err
    assert "nothing was kept" in err and "start again with: dlo-data generate" in err
    assert not out.exists()
