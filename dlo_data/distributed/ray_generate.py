"""`dlo-data generate --ray`: Newton generation on a Ray cluster, one warm model per actor.

Each actor (one per GPU, or one per CPU) builds its runner of W worlds once
(`dlo_data.sim.driver.make_runner`) and runs units (episode ranges) on it with the same
`run_episodes` as local generation. Actors only compute and return episode records; the driver
validates, drops duplicates (a retried unit that also finished late), writes shards and commits
the manifest, so `--resume` after a driver crash works exactly as on one machine. The run's
defaults, source, producer and writer come from the same `GenerationPlan` as local generation
(`dlo_data/sim/generate.py`), so a Ray dataset's manifest is the local one's plus the Ray
producer fields `mode` and `actors`.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dlo_data.distributed.mirror import FsspecMirror, is_url
from dlo_data.distributed.units import Unit, default_unit_size, make_units
from dlo_data.errors import DloDataError, MissingDependencyError

if TYPE_CHECKING:
    from dlo_data.sim.recipe import Recipe


def _ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise MissingDependencyError("--ray needs Ray: pip install 'dlo-data[ray]'") from exc
    return ray


def _log(message: str) -> None:
    """A line in the actor's own log file (`log_to_driver` is off): where a cold GPU's minutes
    of kernel compile go, and whether a unit is moving, when the driver's bar cannot say.
    A print, not `logging`: a Ray worker's unconfigured root logger drops INFO lines."""
    print(f"[dlo-data worker {os.getpid()} {time.strftime('%H:%M:%S')}] {message}",
          file=sys.stderr, flush=True)


class _FrameLog:
    """`on_frames` sink that logs a unit's simulated frames at most every 30 s."""

    def __init__(self, unit_id: int) -> None:
        self.unit_id, self.frames, self.last = unit_id, 0, time.perf_counter()

    def __call__(self, n: int) -> None:
        self.frames += n
        now = time.perf_counter()
        if now - self.last >= 30.0:
            self.last = now
            _log(f"unit {self.unit_id}: {self.frames} frames simulated")


class GeneratorWorker:
    """Body of the Ray actor: a warm Newton model that turns units into episode records."""

    def __init__(self, recipe: Recipe | str, seed: int, worlds: int, device: str,
                 overrides: tuple[str, ...] = ()) -> None:
        from dlo_data.sim.generate import warp_setup
        from dlo_data.sim.recipe import load_recipe, with_overrides

        warp_setup()
        _log(f"up: device {device}, {worlds} worlds, "
             f"CUDA_VISIBLE_DEVICES={os.environ.get('CUDA_VISIBLE_DEVICES', '')!r}")
        # the driver's recipe exactly (overrides such as --solver-path included): the manifest
        # records that recipe, so every actor must simulate it. The driver sends the Recipe
        # itself; a name or path (and overrides) is still taken, loaded here.
        if isinstance(recipe, str):
            recipe = load_recipe(recipe)
        self.recipe = with_overrides(recipe, list(overrides)) if overrides else recipe
        self.seed = seed
        self.worlds = worlds
        self.device = device
        self.runner: Any = None

    def pid(self) -> int:
        return os.getpid()

    def run_unit(self, unit: Unit) -> dict[str, Any]:
        from dlo_data.sim.driver import make_runner, run_episodes
        from dlo_data.sim.generate import engine_versions

        t0 = time.perf_counter()
        if self.runner is None:
            self.runner = make_runner(self.recipe, self.worlds, self.device)
            _log(f"{self.worlds} worlds built on {self.device} in {time.perf_counter() - t0:.1f} s")
        events: list[tuple[str, dict[str, Any]]] = []
        frames = _FrameLog(unit.unit_id)
        records = list(run_episodes(
            self.recipe, self.seed, unit.episodes, self.runner,
            on_event=lambda name, detail: events.append((name, detail)),
            on_frames=frames,
        ))
        seconds = time.perf_counter() - t0
        _log(f"unit {unit.unit_id}: {len(records)} episodes in {seconds:.1f} s")
        return {"unit": unit.unit_id, "records": records, "events": events, "pid": os.getpid(),
                "seconds": seconds, "engine": engine_versions()}


@dataclass
class RaySummary:
    out: str
    episodes_written: int = 0
    transitions_written: int = 0
    duplicates_dropped: int = 0
    units: int = 0
    workers: int = 0
    seconds: float = 0.0
    per_worker_seconds: dict[int, float] = field(default_factory=dict)

    @property
    def transitions_per_s(self) -> float:
        return self.transitions_written / max(self.seconds, 1e-9)


def _resource_text(resources: dict[str, float]) -> str:
    keys = ("CPU", "GPU")
    return ", ".join(f"{k} {resources.get(k, 0):g}" for k in keys)


def init_ray(address: str | None, num_cpus: int | None = None) -> Any:
    """Connect to a cluster (`auto` or an address) or start a local one (`local` / None)."""
    ray = _ray()
    if ray.is_initialized():
        return ray
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "ignore_reinit_error": True}
    if address in (None, "", "local"):
        ray.init(num_cpus=num_cpus, **kwargs)
    else:
        ray.init(address=address, **kwargs)
    return ray


def _actors_alive(ray: Any, pool: list[Any]) -> int | None:
    """How many of `pool` the cluster's control store lists as ALIVE (None if it can't say).

    Reads the GCS actor table directly: the public state API needs the dashboard, which we do
    not start. A restarting actor (Ray replacing a killed worker) does not count as alive.
    """
    try:
        from ray._private import state

        return sum(state.actors(actor_id=a._actor_id.hex()).get("State") == "ALIVE"
                   for a in pool)
    except Exception:  # private API: a Ray upgrade may move it; the bar then shows "?"
        return None


def generate_on_ray(
    recipe_ref: str | Recipe,
    out: str,
    *,
    episodes: int | None = None,
    seed: int | None = None,
    worlds: int | None = None,
    device: str = "cpu",
    address: str | None = "local",
    actors: int | None = None,
    unit_size: int | None = None,
    resume: bool = False,
    staging: str | None = None,
    progress: bool = True,
    on_unit_done: Callable[[dict[str, Any], list[Any]], None] | None = None,
    overrides: Sequence[str] = (),
    solver_path: str | None = None,
    commit_interval_s: float = 60.0,
) -> RaySummary:
    """Generate `episodes` episodes of a recipe on Ray and write them to `out` (path or URL).

    `recipe_ref` is a `Recipe` (as `generate_dataset` takes) or a shipped name or path.
    `overrides` ("section.key=value", e.g. "solver.path=fused") and `solver_path` (the CLI's
    --solver-path) change the recipe as they do for local generation; the actors simulate the
    resulting recipe, and the manifest records it. The driver commits after every unit, and
    within one when the writer's policy says so (a shard's worth, `commit_interval_s`).
    """
    from dlo_data.sim.generate import GenerationPlan, warp_setup
    from dlo_data.sim.recipe import load_recipe, with_overrides

    warp_setup()  # also sets the kernel-cache default that local Ray workers inherit
    overrides = tuple(overrides) + ((f"solver.path={solver_path}",) if solver_path else ())
    recipe = load_recipe(recipe_ref) if isinstance(recipe_ref, str) else recipe_ref
    recipe = with_overrides(recipe, list(overrides)) if overrides else recipe
    mirror = None
    local = Path(out)
    if is_url(out):
        local = Path(staging or tempfile.mkdtemp(prefix="dlo-data-staging-"))
        mirror = FsspecMirror(local, out)
        if resume:
            mirror.pull_manifest()
    plan = GenerationPlan.make(recipe, local, episodes=episodes, seed=seed, device=device,
                               worlds=worlds, resume=resume)
    seed, n_episodes = plan.seed, plan.episodes
    ray = init_ray(address)
    gpu = device.startswith("cuda")
    resources = ray.cluster_resources()
    if gpu and resources.get("GPU", 0) < 1:
        # a GPU actor would wait forever for a GPU the cluster does not have
        raise DloDataError(f"--device {device} with --ray: the Ray cluster has no GPU "
                           f"(resources: {_resource_text(resources)}); start the workers on GPU "
                           "machines, or generate with --device cpu")
    n_actors = actors or max(1, int(resources.get("GPU" if gpu else "CPU", 1)))
    # the driver commits after each unit; within one only when the writer's policy says so
    writer = plan.open_writer(
        local, resume=resume and (local / "manifest.json").exists(),
        producer=plan.producer(mode="ray", actors=n_actors),
        commit="explicit", commit_interval_s=commit_interval_s,
    )
    done = writer.committed_episode_ids
    todo = plan.todo(done)
    asked = plan.batch_worlds(len(todo))
    size = unit_size or default_unit_size(len(todo), asked, n_actors)
    worlds = plan.batch_worlds(len(todo), size)
    # as local generation records it: the worlds each actor batches (None before, 2026-12-22)
    writer.set_producer(worlds=worlds)
    units = make_units(todo, size)
    summary = RaySummary(out=str(out), units=len(units), workers=n_actors)
    if not units:
        writer.close()
        if mirror:
            mirror.sync()
        return summary

    remote_cls = ray.remote(GeneratorWorker).options(
        num_cpus=0 if gpu else 1, num_gpus=1 if gpu else 0, max_restarts=4, max_task_retries=4,
    )
    actor_device = "cuda:0" if gpu else device  # Ray pins one GPU per actor
    pool = [remote_cls.remote(recipe, seed, worlds, actor_device)
            for _ in range(min(n_actors, len(units)))]
    queue = list(units)
    inflight: dict[Any, tuple[Unit, int]] = {}

    def submit(actor_idx: int) -> None:
        if queue:
            u = queue.pop(0)
            inflight[pool[actor_idx].run_unit.remote(u)] = (u, actor_idx)

    for i in range(len(pool)):
        for _ in range(2):  # two units in flight per actor hides the driver's write time
            submit(i)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_episodes, initial=len(done), unit="ep", desc="generate (ray)",
                   dynamic_ncols=True)
    t0 = time.perf_counter()
    written: set[int] = set(done)
    units_done = 0
    n_alive: int | None = None  # last count of live actors, and when it was taken
    alive_at = -1e9

    def show() -> None:
        """Cluster-wide postfix, refreshed every wait: before the first unit lands (worlds being
        built, kernels compiled: minutes on a cold GPU) the bar would otherwise look hung.
        Liveness is asked of the GCS at most every 5 s, not once per finished unit."""
        nonlocal n_alive, alive_at
        if bar is None:
            return
        now = time.perf_counter()
        if now - alive_at >= 5.0:
            n_alive, alive_at = _actors_alive(ray, pool), now
        el = now - t0
        bar.set_postfix(tr_s=f"{summary.transitions_written / max(el, 1e-9):.1f}",
                        workers=f"{'?' if n_alive is None else n_alive}/{len(pool)} alive",
                        units=f"{units_done}/{len(units)}", refresh=True)

    try:
        while inflight:
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=5.0)
            show()
            for ref in ready:
                unit, actor_idx = inflight.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # the actor died more often than Ray retries
                    raise DloDataError(f"unit {unit.unit_id} (episodes {unit.episodes[0]}.."
                                       f"{unit.episodes[-1]}) failed on Ray: {exc}") from exc
                fresh = [r for r in result["records"] if r.episode_id not in written]
                summary.duplicates_dropped += len(result["records"]) - len(fresh)
                if len(fresh) < len(result["records"]):
                    writer.record_event("duplicate_unit_dropped", 1, {"unit": unit.unit_id})
                for name, detail in result["events"]:
                    writer.record_event(name, 1, detail)
                writer.set_producer(**result.get("engine", {}))  # what the actors ran
                for rec in fresh:
                    writer.add(rec)
                    written.add(rec.episode_id)
                    summary.episodes_written += 1
                    summary.transitions_written += rec.n_transitions
                    if writer.commit_due():
                        writer.commit()
                writer.commit()  # a unit's episodes are committed before the next is taken
                if mirror:
                    mirror.sync()
                pid = int(result["pid"])
                summary.per_worker_seconds[pid] = (
                    summary.per_worker_seconds.get(pid, 0.0) + result["seconds"])
                units_done += 1
                if bar is not None:
                    bar.update(len(fresh))
                    show()
                if on_unit_done is not None:
                    on_unit_done(result, pool)
                submit(actor_idx)
    finally:
        if bar is not None:
            bar.close()
        writer.close()
        if mirror:
            mirror.sync()
        for a in pool:
            ray.kill(a)
    summary.seconds = time.perf_counter() - t0
    return summary
