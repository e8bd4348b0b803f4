"""`dlo-data generate` as a library call: recipe + seed -> validated, committed dataset.

Episode ids are 0..N-1. A resumed run asks the writer which episodes are committed and simulates
only the rest, each from its own seed, so the finished dataset has the same ids and actions as an
uninterrupted run. SIGINT stops stepping and commits every finished episode; SIGKILL loses at most
the episodes since the last commit (`commit_interval_s`), never a committed one.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dlo_data.errors import DloDataError, MissingDependencyError
from dlo_data.outputs import check_output_folder
from dlo_data.sim.recipe import Recipe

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


def default_worlds(device: str, remaining: int) -> int:
    """Worlds to batch: on CPU few (Warp's CPU backend is one thread), on GPU thousands."""
    cap = 4096 if device.startswith("cuda") else 8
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


def check_run_arguments(out: Path, episodes: int | None, device: str, worlds: int | None) -> None:
    """Refuse bad arguments before Newton and Warp load and before anything is written."""
    if episodes is not None and episodes < 1:
        raise DloDataError(f"--episodes must be >= 1 (got {episodes})")
    check_device_arguments(device, worlds)
    check_output_folder(out)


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
) -> GenerateSummary:
    """Simulate the missing episodes of `out` and commit them; returns what was done."""
    check_run_arguments(Path(out), episodes, device, worlds)
    _require_sim()
    wp = warp_setup()
    import newton
    from tqdm import tqdm

    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes
    from dlo_data.store.writer import DatasetWriter

    out = Path(out)
    seed, episodes = run_defaults(out, recipe, seed, episodes, resume)
    if episodes < 1:
        raise DloDataError("--episodes must be >= 1")
    if device.startswith("cuda") and not wp.is_cuda_available():
        raise DloDataError(f"device {device!r} requested but Warp sees no CUDA device")
    t0 = time.perf_counter()
    with DatasetWriter(
        out,
        producer={"command": "generate", "device": device, "worlds": worlds,
                  "newton": newton.__version__, "warp": wp.config.version},
        source=source_info(recipe, seed, episodes),
        rules=recipe.rules(),
        resume=resume,
        commit_interval_s=commit_interval_s,
    ) as writer:
        done_ids = writer.committed_episode_ids
        todo = [e for e in range(episodes) if e not in done_ids]
        n_worlds = worlds or default_worlds(device, len(todo))
        writer.manifest.producer["worlds"] = n_worlds
        summary = GenerateSummary(out, episodes, 0, episodes - len(todo), 0, 0, 0.0, False,
                                  device, n_worlds)
        if not todo:
            summary.seconds = time.perf_counter() - t0
            return summary
        bar = tqdm(total=len(todo), unit="ep", disable=not progress, dynamic_ncols=True,
                   desc=f"generate {recipe.name}")
        bar.set_postfix_str("building worlds / compiling kernels")
        runner = BatchRunner(recipe, min(n_worlds, len(todo)), device)
        t_sim = time.perf_counter()
        counts = {"records": 0}

        def on_event(name: str, detail: dict[str, Any]) -> None:
            summary.regenerated += 1
            writer.record_event(name, 1, detail)

        def on_frames(_n: int) -> None:
            if not progress:
                return
            done_tr = counts["records"] * recipe.transitions + int(runner.steps().sum())
            rate = done_tr / max(time.perf_counter() - t_sim, 1e-9)
            bar.set_postfix_str(f"{done_tr} transitions, {rate:.2f} tr/s", refresh=False)

        poll = poll_frames or (20 if device.startswith("cuda") else 1)
        try:
            for rec in run_episodes(recipe, seed, todo, runner, poll_frames=poll,
                                    on_event=on_event, on_frames=on_frames):
                writer.add(rec)
                counts["records"] += 1
                summary.episodes_done += 1
                summary.transitions += rec.n_transitions
                bar.update(1)
        except KeyboardInterrupt:
            summary.interrupted = True
        finally:
            bar.close()
        summary.seconds = time.perf_counter() - t0
    return summary
