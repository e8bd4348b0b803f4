"""`dlo-data generate` as a library call: recipe + seed -> validated, committed dataset.

Episode ids are 0..N-1. A resumed run asks the writer which episodes are committed and simulates
only the rest, each from its own seed, so the finished dataset has the same ids and actions as an
uninterrupted run. SIGINT stops stepping and commits every finished episode; SIGKILL loses at most
the episodes since the last commit (`commit_interval_s`), never a committed one.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dlo_data.errors import DloDataError, MissingDependencyError
from dlo_data.out_folder import check_dataset_out, remove_unused_dataset
from dlo_data.sim.interrupt import StopSignals
from dlo_data.sim.recipe import Recipe

if TYPE_CHECKING:
    from dlo_data.store.writer import DatasetWriter

STIFFNESS_DECISION = (
    "Table I stiffness 0.005 read as a bending rigidity EI [N m^2] (Newton <= 1.1 convention), "
    "i.e. Newton 1.8 add_rod(bend_stiffness = EI / segment_length); the literal per-joint 0.005 "
    "gives a chain-like rope with 50-80 degree kinks and ~3x the grasp error"
)


@dataclass
class GenerateSummary:
    out: Path
    episodes_total: int
    episodes_done: int
    episodes_skipped: int
    transitions: int
    regenerated: int
    seconds: float
    interrupted: bool
    device: str
    worlds: int
    seed: int | None = None
    signal: int | None = None  # the signal that stopped the run (SIGINT, SIGTERM)
    committed: int = 0  # episodes the dataset holds after the run (earlier runs included)
    removed: bool = False  # nothing was committed: the new, empty dataset folder is gone
    budget_reached: bool = False  # --max-minutes held episodes back: the rest is for --resume


def default_worlds(device: str, remaining: int) -> int:
    """Worlds to batch: on CPU few (Warp's CPU backend is one thread), on GPU thousands. 2048 on
    CUDA: per world-substep the H100 took 3.06 us at W = 2048 against 3.43 at 1024 and at 4096
    (docs/generate.md), and a smaller batch loses fewer unfinished episodes at a stop."""
    cap = 2048 if device.startswith("cuda") else 8
    return max(1, min(cap, remaining))


def warp_setup() -> Any:
    """Import Warp with our kernel cache default and without its banner and per-module lines."""
    os.environ.setdefault("WARP_CACHE_PATH", str(Path.home() / ".cache" / "dlo-data-warp"))
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    return wp


def run_defaults(out: Path, recipe: Recipe, seed: int | None, episodes: int | None,
                 resume: bool) -> tuple[int, int]:
    """Seed and episode count of a run: as given, else (when resuming) the dataset's, else the
    recipe's."""
    from dlo_data.store.manifest import load_manifest

    if resume and (Path(out) / "manifest.json").exists():
        old = load_manifest(out).source
        seed = int(old.get("seed", recipe.seed)) if seed is None else seed
        episodes = int(old.get("episodes", recipe.episodes)) if episodes is None else episodes
    seed = recipe.seed if seed is None else int(seed)
    episodes = recipe.episodes if episodes is None else int(episodes)
    return seed, episodes


DEVICE_PATTERN = re.compile(r"cpu|cuda(:\d+)?")


def check_run_arguments(out: str | Path | None, episodes: int | None, device: str,
                        worlds: int | None, *, seed: int | None = None,
                        resume: bool = False) -> None:
    """Refuse bad arguments before Newton and Warp load and before anything is written;
    `out` (None: a URL the caller checks) must be new, empty, or a dataset with `resume`
    (dlo_data/out_folder.py)."""
    if episodes is not None and episodes < 1:
        raise DloDataError(f"--episodes must be >= 1 (got {episodes})")
    if seed is not None and seed < 0:
        # numpy's SeedSequence takes no negative entropy (a 60-line traceback before)
        raise DloDataError(f"--seed must be >= 0 (got {seed})")
    if seed is not None and seed >= 2**63:  # the manifest stores it as a JSON/int64 number
        raise DloDataError(f"--seed must be below 2**63 (got {seed})")
    check_device_arguments(device, worlds)
    if out is not None:
        check_dataset_out(out, resume=resume)


def check_device_arguments(device: str, worlds: int | None) -> None:
    """`--device` and `--worlds`, checked before Newton and Warp load."""
    if worlds is not None and worlds < 1:
        raise DloDataError(f"--worlds must be >= 1 (got {worlds})")
    if not DEVICE_PATTERN.fullmatch(device):
        raise DloDataError(f"--device must be cpu, cuda or cuda:N (got {device!r})")


def _require_sim() -> None:
    try:
        import newton  # noqa: F401
        import warp  # noqa: F401
    except ImportError as exc:
        raise MissingDependencyError(
            f"generation needs Newton and Warp ({exc.name} is missing); "
            "install them with: pip install 'dlo-data[sim]'"
        ) from exc


ENGINES = {
    "newton": "newton SolverVBD (rod capsules)",
    "fused": "newton SolverVBD (rod capsules), iterations fused per world (dlo_data/sim/fused.py)",
}


def source_info(recipe: Recipe, seed: int, episodes: int) -> dict[str, Any]:
    return {
        "kind": "sim",
        "recipe_name": recipe.name,
        "recipe_file": Path(recipe.source_path).name if recipe.source_path else "",
        "recipe_sha256": recipe.sha256(),
        "recipe": recipe.to_dict(),
        "seed": int(seed),
        "episodes": int(episodes),
        "engine": ENGINES[recipe.solver.path],
        "bend_stiffness_convention": recipe.rope.bend_stiffness_convention,
        "bend_stiffness_per_joint": recipe.rope.bend_stiffness_per_joint,
        "stiffness_decision": STIFFNESS_DECISION,
    }


def engine_versions() -> dict[str, str]:
    """The Newton and Warp versions this process simulates with (the manifest's producer)."""
    import newton

    wp = warp_setup()
    return {"newton": newton.__version__, "warp": wp.config.version}


@dataclass
class GenerationPlan:
    """What a generation run makes and how its manifest describes it, decided in one place for
    the local path (`generate_dataset`) and the Ray path
    (`dlo_data.distributed.ray_generate.generate_on_ray`), so the two write the same dataset
    and the same manifest for the same recipe and options.

    `seed` and `episodes` are the run's (given, else a resumed dataset's, else the recipe's);
    `worlds` is what was asked (None: `default_worlds`)."""

    recipe: Recipe
    seed: int
    episodes: int
    device: str
    worlds: int | None = None

    @classmethod
    def make(cls, recipe: Recipe, out: Path, *, episodes: int | None, seed: int | None,
             device: str, worlds: int | None, resume: bool) -> GenerationPlan:
        seed, n = run_defaults(out, recipe, seed, episodes, resume)
        if n < 1:
            raise DloDataError("--episodes must be >= 1")
        return cls(recipe, seed, n, device, worlds)

    def source(self) -> dict[str, Any]:
        return source_info(self.recipe, self.seed, self.episodes)

    def producer(self, **run: Any) -> dict[str, Any]:
        """The manifest's producer block: command, device, the worlds asked (`batch_worlds`
        replaces it with those batched), plus `run` (engine versions, Ray's mode and actors)."""
        return {"command": "generate", "device": self.device, "worlds": self.worlds, **run}

    def open_writer(self, out: Path, *, resume: bool, producer: dict[str, Any],
                    **policy: Any) -> DatasetWriter:
        """The run's `DatasetWriter`; `policy` is its commit policy (mode, interval, budget)."""
        from dlo_data.store.writer import DatasetWriter

        return DatasetWriter(out, producer=producer, source=self.source(),
                             rules=self.recipe.rules(), resume=resume, **policy)

    def todo(self, committed: set[int]) -> list[int]:
        """Episode ids still to simulate, in order (ids 0..N-1 not committed)."""
        return [e for e in range(self.episodes) if e not in committed]

    def batch_worlds(self, n_todo: int, cap: int | None = None) -> int:
        """Worlds one runner batches: the asked (or default) count, no more than the episodes
        it gets (`cap`: a Ray unit's size)."""
        n = self.worlds or default_worlds(self.device, n_todo)
        return max(1, min(n, cap if cap is not None else n))


# Finished episodes held in memory before a commit is forced: what one commit writes in about
# this many seconds (the writer's `commit_budget_s`, measured on each commit), so a stop never
# waits long for its last commit (a 128 MB shard is ~30 s of writing with MCAP on one core).
COMMIT_BUDGET_S = 3.0
# Runs projected to take longer than this get a warning with the projected time, from the
# frame rate measured over the first ESTIMATE_AFTER_S seconds of simulation.
LONG_RUN_S = 3600.0
ESTIMATE_AFTER_S = 10.0
# the progress bar's transitions/s are over about this many seconds of the run's recent past
RATE_WINDOW_S = 60.0


def generate_dataset(
    recipe: Recipe,
    out: Path,
    *,
    episodes: int | None = None,
    seed: int | None = None,
    device: str = "cpu",
    worlds: int | None = None,
    resume: bool = False,
    commit_interval_s: float = 60.0,
    progress: bool = True,
    poll_frames: int | None = None,
    handle_signals: bool = False,
    on_stop: Callable[[GenerateSummary], None] | None = None,
    say: Callable[[str], None] | None = None,
    max_minutes: float | None = None,
) -> GenerateSummary:
    """Simulate the missing episodes of `out` and commit them; returns what was done.

    `handle_signals` (the CLI sets it; it needs the main thread): SIGINT/SIGTERM stop the run
    between frames instead of raising KeyboardInterrupt (dlo_data/sim/interrupt.py); every
    finished episode is committed and `summary.interrupted` set. If the loop cannot stop in
    time (a long kernel compile, a stuck device call, a second Ctrl-C) the finished episodes
    are committed from the watchdog thread, `on_stop(summary)` prints what was kept, and the
    process ends with 128 + the signal number. A run that ends (stopped or failed) before its
    first episode is committed removes the dataset files it made in a new or empty folder: an
    empty dataset is not a result and would block the rerun. `say` gets one-line notes for the
    user (the projected duration of a long run). `max_minutes` is a time budget from the call:
    no episode starts that would not finish within it (`dlo_data.sim.driver.TimeBudget`), and
    the run ends, committed, when the started ones are done.
    """
    if max_minutes is not None and not max_minutes > 0:
        raise DloDataError(f"--max-minutes must be > 0 (got {max_minutes:g})")
    deadline = None if max_minutes is None else time.monotonic() + 60.0 * max_minutes
    check_run_arguments(Path(out), episodes, device, worlds, seed=seed, resume=resume)
    out = Path(out)
    fresh = not (out / "manifest.json").is_file()
    created = not out.exists()
    state: dict[str, Any] = {"writer": None, "summary": None}
    lock = threading.Lock()  # the writer's one user at a time: the loop or the watchdog

    def forced(signum: int) -> None:
        """The watchdog's way out: commit what is finished, say so, clean an empty run."""
        with lock:
            w, summary = state["writer"], state["summary"]
            if w is not None:
                try:
                    w.close()
                except Exception as exc:  # noqa: BLE001 - the process ends right after
                    _note(say, f"error: the last commit failed ({exc})")
            if summary is None:
                summary = GenerateSummary(out, episodes or recipe.episodes, 0, 0, 0, 0, 0.0,
                                          True, device, worlds or 0, seed=seed)
            summary.interrupted = True
            summary.signal = signum
            summary.committed = _committed(out)
            if fresh and not summary.committed:
                summary.removed = remove_unused_dataset(out, created=created)
            if on_stop is not None:
                on_stop(summary)

    stops = StopSignals(forced) if handle_signals else None
    try:
        with stops if stops is not None else contextlib.nullcontext():
            summary = _generate(recipe, out, episodes, seed, device, worlds, resume,
                                commit_interval_s, progress, poll_frames, stops, state, lock,
                                say, deadline)
    except BaseException:
        if fresh and not _committed(out):
            remove_unused_dataset(out, created=created)
        raise
    summary.committed = _committed(out)
    if fresh and not summary.committed:
        summary.removed = remove_unused_dataset(out, created=created)
    return summary


def _committed(out: Path) -> int:
    """Episodes the manifest on disk names now (0 when there is none or it cannot be read)."""
    from dlo_data.store.manifest import load_manifest

    try:
        return len(load_manifest(out).episodes.id) if (out / "manifest.json").is_file() else 0
    except DloDataError:
        return 0


def _note(say: Callable[[str], None] | None, line: str) -> None:
    if say is not None:
        say(line)


def _generate(
    recipe: Recipe, out: Path, episodes: int | None, seed: int | None, device: str,
    worlds: int | None, resume: bool, commit_interval_s: float, progress: bool,
    poll_frames: int | None, stops: StopSignals | None, state: dict[str, Any],
    lock: threading.Lock, say: Callable[[str], None] | None, deadline: float | None = None,
) -> GenerateSummary:
    _require_sim()
    wp = warp_setup()
    import newton
    from tqdm import tqdm

    from dlo_data.sim.driver import TimeBudget, make_runner, run_episodes
    from dlo_data.sim.phases import DONE, INIT_SETTLE, SETTLE

    plan = GenerationPlan.make(recipe, out, episodes=episodes, seed=seed, device=device,
                               worlds=worlds, resume=resume)
    seed, episodes = plan.seed, plan.episodes
    if device.startswith("cuda") and not wp.is_cuda_available():
        raise DloDataError(f"device {device!r} requested but Warp sees no CUDA device")
    t0 = time.perf_counter()
    with plan.open_writer(
        out, resume=resume,
        producer=plan.producer(newton=newton.__version__, warp=wp.config.version),
        commit_interval_s=commit_interval_s, commit_budget_s=COMMIT_BUDGET_S,
    ) as writer:
        todo = plan.todo(writer.committed_episode_ids)
        n_worlds = plan.batch_worlds(len(todo), len(todo) or None)
        writer.set_producer(worlds=n_worlds)  # the worlds batched, as Ray records them
        summary = GenerateSummary(out, episodes, 0, episodes - len(todo), 0, 0, 0.0, False,
                                  device, n_worlds)
        summary.seed = seed
        with lock:
            state["writer"], state["summary"] = writer, summary
        if not todo:
            summary.seconds = time.perf_counter() - t0
            return summary
        bar = tqdm(total=len(todo), unit="ep", disable=not progress, dynamic_ncols=True,
                   desc=f"generate {recipe.name}")
        bar.set_postfix_str("building worlds / compiling kernels")
        runner = make_runner(recipe, n_worlds, device, episodes=len(todo))
        if stops is not None:
            stops.phase = "simulating"
        t_sim = time.perf_counter()
        counts = {"records": 0, "frames": 0, "estimated": False}
        history: deque[tuple[float, int]] = deque([(0.0, 0)])

        def on_event(name: str, detail: dict[str, Any]) -> None:
            summary.regenerated += 1
            writer.record_event(name, 1, detail)

        def on_frames(n: int) -> None:
            counts["frames"] += n
            elapsed = time.perf_counter() - t_sim
            if not counts["estimated"] and elapsed >= ESTIMATE_AFTER_S:
                counts["estimated"] = True
                line = long_run_note(recipe, len(todo), runner.n_worlds, device,
                                     counts["frames"] / elapsed)
                if line:
                    if progress:
                        bar.write(line, file=sys.stderr)
                    else:
                        _note(say, line)
            if not progress:
                return
            # finished episodes' transitions, and apart those of episodes still running (a
            # parked or finished world's counter is not counted again)
            phase, steps = runner.phases(), runner.steps()
            busy = (phase >= INIT_SETTLE) & (phase <= SETTLE)
            running = int(steps[busy].sum())
            finished = summary.transitions + int(steps[phase == DONE].sum())  # DONE: not
            total = finished + running  # harvested yet
            # the rate over the last minute: since the start it would include world building
            # and kernel compiles (~1 min cold on a GPU), and the benchmark compares steady rates
            history.append((elapsed, total))
            while len(history) > 2 and elapsed - history[1][0] >= RATE_WINDOW_S:
                history.popleft()
            t_then, n_then = history[0]
            rate = (total - n_then) / max(elapsed - t_then, 1e-9)
            bar.set_postfix_str(f"{finished} transitions in finished episodes, "
                                f"{running} in running ones, {rate:.2f} tr/s (last minute)",
                                refresh=False)

        poll = poll_frames or (20 if device.startswith("cuda") else 1)
        budget = TimeBudget(deadline) if deadline is not None else None
        note = last_wave_note(len(todo), runner.n_worlds)
        if note and budget is None:
            if progress:
                bar.write(note, file=sys.stderr)
            else:
                _note(say, note)
        try:
            for rec in run_episodes(recipe, seed, todo, runner, poll_frames=poll,
                                    on_event=on_event, on_frames=on_frames, stop=stops,
                                    budget=budget):
                with lock:
                    writer.add(rec)  # commits by the writer's policy (interval, budget, size)
                    counts["records"] += 1
                    summary.episodes_done += 1
                    summary.transitions += rec.n_transitions
                bar.update(1)
        except KeyboardInterrupt:  # a library call without handle_signals
            summary.interrupted = True
        finally:
            bar.close()
            if stops is not None:
                stops.phase = "finishing"
        if stops is not None and stops.requested():
            summary.interrupted = True
            summary.signal = stops.signum
        summary.budget_reached = budget is not None and budget.reached
        with lock:
            writer.close()  # commits the buffered episodes
        summary.seconds = time.perf_counter() - t0
    return summary


def frames_per_transition(recipe: Recipe) -> float:
    """Frames one transition takes: manipulation plus a typical settle (measured on forwarddlo:
    ~43 frames, 103 in all); at least the settle test's minimum."""
    st = recipe.settle
    settle = max(st.window_frames * st.quiet_windows, 43)
    return float(recipe.manip_frames + min(settle, st.max_frames))


def long_run_note(recipe: Recipe, episodes: int, worlds: int, device: str,
                  frames_per_s: float) -> str | None:
    """One line when the run, at the measured frame rate, takes longer than LONG_RUN_S."""
    if frames_per_s <= 0:
        return None
    per_episode = recipe.transitions * frames_per_transition(recipe)
    seconds = episodes * per_episode / (frames_per_s * worlds)
    if seconds < LONG_RUN_S:
        return None
    tr_s = frames_per_s * worlds / frames_per_transition(recipe)
    hint = (" A GPU runs it hundreds of times faster (--device cuda:0, docs/generate.md); "
            "Ctrl-C stops and keeps what is finished, --resume continues."
            if not device.startswith("cuda") else
            " Ctrl-C stops and keeps what is finished, --resume continues.")
    return (f"note: at the measured {frames_per_s:.1f} frames/s x {worlds} worlds on {device} "
            f"(~{tr_s:.2f} transitions/s), these {episodes:,} episodes take about "
            f"{_duration(seconds)}.{hint}")


# a last wave with more idle worlds than this share of the batch gets a note
IDLE_NOTE_SHARE = 0.25


def last_wave_note(episodes: int, worlds: int) -> str | None:
    """One line when the episodes leave the last wave of the batch mostly idle.

    Why: the worlds run in lockstep, so an idle world costs as much GPU time as a busy one; a
    run of 5,000 episodes on 2,048 worlds spends its last third of a wave with 1,144 of them
    idle. Episodes that are a multiple of the worlds (or `--max-minutes`) avoid it.
    """
    if worlds <= 1 or episodes <= worlds:
        return None
    waves = -(-episodes // worlds)
    idle = waves * worlds - episodes
    if idle <= IDLE_NOTE_SHARE * worlds:
        return None
    waste = idle / (waves * worlds)
    return (f"note: {episodes:,} episodes on {worlds:,} worlds leave {idle:,} worlds idle in the "
            f"last of {waves} waves (~{100 * waste:.0f} % of the GPU time, as the worlds run in "
            f"lockstep); --episodes {waves * worlds:,} or {(waves - 1) * worlds:,} fills every "
            "wave, --max-minutes bounds the run by time")


def _duration(seconds: float) -> str:
    if seconds >= 2 * 86400:
        return f"{seconds / 86400:.0f} days"
    if seconds >= 2 * 3600:
        return f"{seconds / 3600:.0f} hours"
    return f"{seconds / 60:.0f} minutes"
