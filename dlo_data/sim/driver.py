"""The generation loop: keep every world busy with episodes, harvest, validate, regenerate.

Episodes are handed out in id order to whichever world is free; a world whose physics failed
(or whose finished episode breaks the dataset rules) gets the same episode back with the next
attempt number, i.e. a fresh, recorded sub-seed. Output order follows completion, not id.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from dlo_data.checks import check_record
from dlo_data.errors import RegenerationLimitError
from dlo_data.records import EpisodeRecord
from dlo_data.sim.episodes import episode_load, plan_episode, sub_seed, to_record
from dlo_data.sim.phases import DONE, FAILED, fault_text
from dlo_data.sim.recipe import Recipe

if TYPE_CHECKING:
    from dlo_data.sim.batch import BatchRunner, EpisodeLoad, Harvest


@runtime_checkable
class EpisodeRunner(Protocol):
    """What `run_episodes` needs of a runner: W worlds that each run one loaded episode through
    the phase machine (`dlo_data/sim/phases.py`) and hand back what they recorded.
    `BatchRunner` is the one implementation (built by `make_runner`); a test stub, or another
    engine, only has to provide these."""

    n_worlds: int

    def load(self, worlds: list[int], episodes: list[EpisodeLoad]) -> None:
        """Start `episodes[i]` on world `worlds[i]` (INIT_SETTLE)."""

    def park(self, worlds: list[int]) -> None:
        """Leave `worlds` idle (IDLE): nothing left to give them."""

    def run_frames(self, count: int) -> None:
        """Advance every world `count` frames (may return before the device has)."""

    def phases(self) -> np.ndarray:
        """(W,) phase code per world; waits for the queued frames."""

    def steps(self) -> np.ndarray:
        """(W,) transitions recorded so far per world."""

    def faults(self) -> np.ndarray:
        """(W,) fault word per world (bits of `phases.FAULT_NAMES`)."""

    def harvest(self, w: int) -> Harvest:
        """World `w`'s recorded episode (after DONE), copied to the host."""


def make_runner(recipe: Recipe, worlds: int, device: str, *, episodes: int | None = None,
                use_graph: bool = True) -> BatchRunner:
    """The one place generation builds its runner: `worlds` worlds of `recipe` on `device`, no
    more than the `episodes` it will run (a world with no episode would only be parked)."""
    from dlo_data.sim.batch import BatchRunner

    n = max(1, min(worlds, episodes)) if episodes is not None else worlds
    return BatchRunner(recipe, n, device, use_graph=use_graph)


@dataclass
class _Slot:
    episode: int
    attempt: int
    actions: Any
    start_frame: int = 0


class TimeBudget:
    """Start no episode that would not finish before a deadline: a run on a leased GPU ends with
    its last started episodes done instead of losing them to a stop at the deadline.

    Why: on a GPU the worlds run in lockstep and an episode takes minutes (forwarddlo at W =
    2048 on an H100: 56 transitions x ~1,030 substeps x 6.3 ms = ~6 min), so a stop at a fixed
    time throws away about half an episode of every world's work (a quarter of a 13-minute
    run). An episode's length is estimated as a high quantile (`QUANTILE`) of the frame counts of
    the episodes finished so far times the recent median seconds per frame (the first polls,
    which include kernel compiles, are not used); until one episode has finished, every free
    world gets one. A high quantile, not the median: forwarddlo episodes' settle times spread
    their lengths widely, and the run ends when its slowest started episode does (an H100 run
    at W = 2048 that used the median ran 3 minutes past a 14.5-minute budget, docs/generate.md).
    """

    QUANTILE = 0.95

    def __init__(self, deadline: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.deadline, self.clock = deadline, clock
        self.frames_per_episode: deque[int] = deque(maxlen=256)
        self.seconds_per_frame: deque[float] = deque(maxlen=32)
        self.reached = False  # an episode was held back: the run ends before its episodes do

    def polled(self, frames: int, seconds: float) -> None:
        if frames > 0:
            self.seconds_per_frame.append(seconds / frames)

    def finished(self, frames: int) -> None:
        self.frames_per_episode.append(frames)

    def expected_s(self) -> float | None:
        """Seconds a new episode is expected to take; None before one has finished."""
        if not self.frames_per_episode or not self.seconds_per_frame:
            return None
        frames = np.quantile(np.asarray(self.frames_per_episode), self.QUANTILE)
        return float(frames * np.median(self.seconds_per_frame))

    def allows_start(self) -> bool:
        expected = self.expected_s()
        if expected is None:
            return True
        if self.clock() + expected <= self.deadline:
            return True
        self.reached = True
        return False


EventSink = Callable[[str, dict[str, Any]], None]

# Longest host-device round trip of one poll: on a GPU, frames are queued without waiting, so a
# stop request waits for the frames already queued; polls that take longer than this get fewer
# frames (a 2,048-world batch ran ~1.2 s per 20 frames, the fused path ~6 s).
MAX_POLL_S = 1.0


def run_episodes(
    recipe: Recipe,
    seed: int,
    episodes: Iterable[int],
    runner: EpisodeRunner,
    *,
    poll_frames: int = 10,
    on_event: EventSink | None = None,
    on_frames: Callable[[int], None] | None = None,
    stop: Callable[[], bool] | None = None,
    check: bool = True,
    first_attempt: Mapping[int, int] | None = None,
    budget: TimeBudget | None = None,
) -> Iterator[EpisodeRecord]:
    """Yield finished, rule-abiding episode records while keeping all worlds busy.

    `stop()` is asked before every frame; when it says True the loop harvests the worlds that
    have finished and ends, leaving unfinished episodes unrecorded (a resumed run redoes them
    from their seeds). A poll (frames between two reads of the worlds' phases) is cut to about
    `MAX_POLL_S` of wall time, so a stop never waits for many queued GPU frames.
    `check=False` yields finished episodes even when they break the dataset rules (for
    diagnostics, never for data).
    `first_attempt` starts an episode at a recorded attempt instead of 0: re-simulating a stored
    episode (`dlo-data verify --resimulate`) must replay the sub-seed that produced it.
    `budget` holds back episodes that would not finish before its deadline (`TimeBudget`): the
    loop then ends when the started ones are done, and the rest are left for a resumed run.
    """
    fresh = iter(episodes)
    retries: deque[tuple[int, int]] = deque()
    slots: dict[int, _Slot] = {}
    free = list(range(runner.n_worlds))
    rules = recipe.rules()

    frame_no = 0  # frames run so far: an episode's length is frame_no at its end minus at load

    def fill() -> None:
        worlds, loads = [], []
        # one budget decision per fill: the worlds freed in one poll start at the same moment
        allowed = budget is None or not free or budget.allows_start()
        while free and allowed:
            if retries:
                e, attempt = retries.popleft()
            else:
                nxt = next(fresh, None)
                if nxt is None:
                    break
                e = int(nxt)
                attempt = int(first_attempt.get(e, 0)) if first_attempt else 0
            nodes, actions = plan_episode(recipe, seed, e, attempt)
            w = free.pop(0)
            slots[w] = _Slot(e, attempt, actions, frame_no)
            worlds.append(w)
            loads.append(episode_load(recipe, nodes, actions))
        runner.load(worlds, loads)
        if free:
            runner.park(free)

    def retry(w: int, reason: str) -> None:
        s = slots.pop(w)
        nxt = s.attempt + 1
        if nxt > recipe.health.max_regenerations:
            raise RegenerationLimitError(
                f"failed {nxt} times in simulation (last: {reason}); the recipe's physics "
                "settings are unstable",
                file=recipe.source_path or None, episode=s.episode,
            )
        if on_event:
            on_event("regenerated", {"episode": s.episode, "attempt": nxt,
                                     "sub_seed": sub_seed(seed, s.episode, nxt),
                                     "reason": reason})
        retries.append((s.episode, nxt))
        free.append(w)

    fill()
    frames = max(1, int(poll_frames))
    stopping = False
    t_poll: float | None = None
    while slots and not stopping:
        t0 = time.perf_counter()
        ran = 0
        for _ in range(frames):
            if stop is not None and stop():
                stopping = True
                break
            runner.run_frames(1)
            ran += 1
        if ran == 0:
            break
        frame_no += ran
        if on_frames:
            on_frames(ran)
        phase = runner.phases()  # waits for the queued frames
        took = time.perf_counter() - t0
        if budget is not None:  # wall time between polls: the host's share (commits) counted
            now = budget.clock()
            if t_poll is not None and frame_no > 2 * frames:  # the first polls compile kernels
                budget.polled(ran, now - t_poll)
            t_poll = now
        if took > MAX_POLL_S and frames > 1:
            frames = max(1, int(frames * MAX_POLL_S / took))
        finished = np.flatnonzero((phase == DONE) | (phase == FAILED))
        if finished.size == 0:
            continue
        faults = runner.faults() if (phase == FAILED).any() else None
        for w in finished.tolist():
            if w not in slots:
                continue
            if phase[w] == FAILED:
                retry(w, fault_text(int(faults[w])))
                continue
            s = slots[w]
            rec = to_record(recipe, s.episode, seed, s.attempt, s.actions, runner.harvest(w))
            problems = check_record(rec, rules) if check else []
            if problems:
                p = problems[0]
                retry(w, f"{p.rule} at step {p.step}: {p.message}")
                continue
            del slots[w]
            free.append(w)
            if budget is not None:
                budget.finished(frame_no - s.start_frame)
            yield rec
        if not stopping and not (stop is not None and stop()):
            fill()
