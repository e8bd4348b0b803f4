"""`dlo-data generate`: simulate rope episodes with Newton VBD under the paper's action law."""

from __future__ import annotations

import shlex
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import typer

from dlo_data.errors import DloDataError
from dlo_data.sim.interrupt import exit_code
from dlo_data.urls import is_url

if TYPE_CHECKING:
    from dlo_data.sim.generate import GenerateSummary

# `dlo_data.sim.recipe.SOLVER_PATHS`, spelled out so `--help` needs no sim import
# (tests/test_core_cli.py checks the two agree)
SolverPath = Literal["newton", "fused"]

# One run's episode ids are listed up front (which are left to do): 10**20 episodes was an
# out-of-memory kill after the folder was made. 10 M is 230x the paper's 43,200 (weeks on a GPU).
MAX_EPISODES = 10_000_000


def generate(
    recipe: str = typer.Option(
        "quick", "--recipe", help="Shipped recipe name (quick, forwarddlo) or path to a .toml."
    ),
    out: str = typer.Option(
        ..., "--out", help="Dataset folder to create (or to resume); with --ray also a URL."
    ),
    episodes: int = typer.Option(
        None, "--episodes", help="Episodes to generate (ids 0..N-1); default: the recipe's."
    ),
    seed: int = typer.Option(None, "--seed", help="Dataset seed; default: the recipe's."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda:0."),
    worlds: int = typer.Option(
        None, "--worlds", help="Ropes simulated at once; default 8 on CPU, 2048 on GPU."
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Finish an interrupted run: skip committed episodes."
    ),
    commit_every: float = typer.Option(
        60.0, "--commit-every", help="Seconds between shard commits (what a SIGKILL may lose)."
    ),
    ray: str | None = typer.Option(
        None, "--ray",
        help="Run on Ray: 'local' (start one here), 'auto' (join the running cluster) or a "
        "cluster address. One actor per GPU (cuda) or per CPU, each with --worlds worlds; the "
        "driver alone writes. --out may then be any fsspec URL (s3://, gs://, file://).",
    ),
    actors: int = typer.Option(
        None, "--actors", help="With --ray: number of generator actors (default: GPUs or CPUs)."
    ),
    solver_path: SolverPath | None = typer.Option(
        None, "--solver-path",
        help="How the VBD iterations run: newton (SolverVBD's launches) or fused (one block per "
        "world, the same equations; docs/generate.md). Default: the recipe's [solver] path.",
    ),
    max_minutes: float = typer.Option(
        None, "--max-minutes",
        help="Time budget: start no episode that would not finish within it (estimated from the "
        "episodes finished so far), end when the started ones are done; --resume makes the "
        "rest. For a leased GPU: a stop at a fixed time loses every running episode.",
    ),
    unit_episodes: int = typer.Option(
        None, "--unit-episodes", min=1,
        help="With --ray: episodes per unit of work (what a killed worker redoes); default 4 x "
        "--worlds, at most each actor's share.",
    ),
) -> None:
    """Generate episodes: per transition the grasped segment(s) are lifted, moved by delta,
    lowered and released, then the rope settles and the state is recorded.

    Ctrl-C (or SIGTERM) stops within seconds: every finished episode is committed, and the
    command prints what it kept and the exact command that continues the run.
    """
    from dlo_data.out_folder import check_no_live_writer, refuse_url
    from dlo_data.sim.generate import check_run_arguments

    if max_minutes is not None and not max_minutes > 0:
        raise DloDataError(f"--max-minutes must be > 0 (got {max_minutes:g})")
    if max_minutes is not None and ray is not None:
        raise DloDataError("--max-minutes applies without --ray only (Ray schedules units of "
                           "work; stop it with Ctrl-C)")
    if not commit_every >= 0:  # nan too: it ran, committing at every chance
        raise DloDataError(f"--commit-every must be >= 0 seconds (got {commit_every:g})")
    if episodes is not None and episodes > MAX_EPISODES:  # the id list alone filled the memory
        raise DloDataError(f"--episodes must be at most {MAX_EPISODES:,} (got {episodes:,}; the "
                           "full forwarddlo recipe is 43,200)")
    if ray is None:
        refuse_url(out, supported="a URL --out needs --ray (the Ray driver mirrors to it)")
    url_out = ray is not None and is_url(out)
    if actors is not None and actors < 1:
        raise DloDataError(f"--actors must be >= 1 (got {actors})")
    if ray is None and (actors is not None or unit_episodes is not None):
        # one driver, one set of options: the two that only Ray schedules are not dropped
        raise DloDataError("--actors and --unit-episodes apply with --ray only")
    # before Newton loads: ranges, device, the output-folder rule, a live writer's name
    if not url_out:  # a live writer is named first: --resume would not help
        check_no_live_writer(Path(out))
    check_cuda_driver(device)
    if resume and episodes is not None and not url_out:
        check_resume_keeps_count(Path(out), episodes)
    check_run_arguments(None if url_out else out, episodes, device, worlds, seed=seed,
                        resume=resume)
    from dlo_data.commands.extras import require

    if ray is not None:  # the actors need Newton; the driver only Ray
        require("generate", "ray", why=" --ray")
    else:
        require("generate", "newton", "warp")
    if ray is not None:
        _generate_on_ray(recipe, out, episodes, seed, device, worlds, resume, ray, actors,
                         unit_episodes, solver_path, commit_every)
        return
    from dlo_data.sim.generate import generate_dataset
    from dlo_data.sim.recipe import load_recipe, with_overrides

    r = load_recipe(recipe)
    if solver_path is not None:
        r = with_overrides(r, [f"solver.path={solver_path}"])

    def again(s: GenerateSummary) -> str:
        return resume_command(recipe, out, episodes=episodes, seed=seed, device=device,
                              worlds=worlds, solver_path=solver_path, commit_every=commit_every)

    def on_stop(s: GenerateSummary) -> None:  # the watchdog's exit (the loop could not stop)
        for line in stop_report(s, again(s)):
            typer.echo(line, err=True)

    s = generate_dataset(
        r, Path(out), episodes=episodes, seed=seed, device=device, worlds=worlds, resume=resume,
        commit_interval_s=commit_every, handle_signals=True, on_stop=on_stop,
        say=lambda line: typer.echo(line, err=True), max_minutes=max_minutes,
    )
    if s.interrupted:
        for line in stop_report(s, again(s)):
            typer.echo(line, err=True)
        raise typer.Exit(exit_code(s.signal or signal.SIGINT))
    typer.echo(
        f"wrote {_n(s.episodes_done, 'episode')} ({_n(s.transitions, 'transition')}) in "
        f"{s.seconds:.0f} s on {s.device} with {_n(s.worlds, 'world')}"
        + (f"; {s.episodes_skipped} already committed" if s.episodes_skipped else "")
        + (f"; {s.regenerated} regenerated" if s.regenerated else "")
    )
    typer.echo(f"data: {s.out.resolve()}")
    if s.budget_reached:
        left = s.episodes_total - s.committed
        typer.echo(f"--max-minutes {max_minutes:g}: {left:,} episodes were not started (none "
                   f"would have finished in time); continue with: {again(s)}", err=True)
    typer.echo(f"look at it:    dlo-data info {_q(out)}")
    typer.echo(f"check it:      dlo-data validate {_q(out)}")


def check_resume_keeps_count(out: Path, episodes: int) -> None:
    """A resume adds episodes, never drops them: `--resume --episodes 1` on a dataset of 2 said
    "1 already committed", exit 0, and left both (ids 0..N-1 are the run's episodes)."""
    from dlo_data.store.manifest import load_manifest

    if not (out / "manifest.json").is_file():
        return
    beyond = sum(1 for e in load_manifest(out).episodes.id if int(e) >= episodes)
    if beyond:
        raise DloDataError(f"--episodes {episodes}: {out} already holds {beyond} episode(s) with "
                           f"ids >= {episodes}; a resume only adds episodes (pass --episodes "
                           "at least the committed count, or leave it out)")


def check_cuda_driver(device: str) -> None:
    """Refuse a CUDA device on a machine without the CUDA driver, before Warp loads: Warp's own
    answer comes after its multi-line "Could not find or load the NVIDIA CUDA driver" warning
    (Linux: the driver is libcuda.so.1; elsewhere Warp's own check decides)."""
    if not device.startswith("cuda") or not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL("libcuda.so.1")
    except OSError:
        raise DloDataError(f"--device {device}: this machine has no CUDA driver (libcuda.so.1 "
                           "cannot be loaded); use --device cpu, or run on a machine with an "
                           "NVIDIA GPU") from None


def _n(count: int, noun: str) -> str:
    """`1 world`, `2 worlds`: the summary lines are read by people."""
    return f"{count:,} {noun}{'' if count == 1 else 's'}"


def _q(arg: str) -> str:
    return shlex.quote(str(arg))


def resume_command(recipe: str, out: str, *, episodes: int | None, seed: int | None,
                   device: str, worlds: int | None, solver_path: str | None,
                   commit_every: float) -> str:
    """The command line that continues this run exactly: the user's own options that decide
    which episodes are made (recipe, solver path, episodes, seed) and how (device, worlds),
    plus --resume; an option left out takes, on resume, the dataset's recorded value."""
    parts = ["dlo-data", "generate", "--recipe", recipe, "--out", str(out), "--resume"]
    if episodes is not None:
        parts += ["--episodes", str(episodes)]
    if seed is not None:
        parts += ["--seed", str(seed)]
    parts += ["--device", device]
    if worlds is not None:
        parts += ["--worlds", str(worlds)]
    if solver_path is not None:
        parts += ["--solver-path", solver_path]
    if commit_every != 60.0:
        parts += ["--commit-every", f"{commit_every:g}"]
    return " ".join(_q(p) for p in parts)


def stop_report(s: GenerateSummary, again: str) -> list[str]:
    """What an interrupted run says: what was committed, where, and how to go on."""
    name = {signal.SIGINT: "Ctrl-C (SIGINT)", signal.SIGTERM: "SIGTERM"}.get(
        s.signal or signal.SIGINT, f"signal {s.signal}")
    if s.removed or (not s.committed and not s.episodes_skipped):
        return [f"stopped by {name} before any episode finished: nothing was kept"
                + (f" ({s.out} removed)" if s.removed else ""),
                f"start again with: {again.replace(' --resume', '', 1)}"]
    left = s.episodes_total - s.committed
    return [
        f"stopped by {name} after {_n(s.episodes_done, 'new episode')} "
        f"({_n(s.transitions, 'transition')})"
        f": {s.committed} of {s.episodes_total} episodes committed in {s.out.resolve()}, "
        f"{left} to go; every committed episode is readable",
        f"continue with: {again}",
    ]


def _generate_on_ray(
    recipe: str, out: str, episodes: int | None, seed: int | None, device: str,
    worlds: int | None, resume: bool, address: str, actors: int | None,
    unit_episodes: int | None, solver_path: str | None = None, commit_every: float = 60.0,
) -> None:
    from dlo_data.distributed.ray_generate import generate_on_ray

    s = generate_on_ray(
        recipe, out, episodes=episodes, seed=seed, worlds=worlds, device=device,
        address=address, actors=actors, resume=resume, unit_size=unit_episodes,
        solver_path=solver_path, commit_interval_s=commit_every,
    )
    typer.echo(
        f"wrote {s.episodes_written} episodes ({s.transitions_written} transitions) in "
        f"{s.seconds:.0f} s on {s.workers} Ray worker(s), {s.units} unit(s): "
        f"{s.transitions_per_s:.2f} tr/s"
        + (f"; {s.duplicates_dropped} duplicate episodes dropped" if s.duplicates_dropped else "")
    )
    typer.echo(f"data: {out}")
    typer.echo(f"look at it:    dlo-data info {out}")


def register(app: typer.Typer) -> None:
    app.command("generate")(generate)
