"""`dlo-data generate`: simulate rope episodes with Newton VBD under the paper's action law."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from dlo_data.urls import is_url

# `dlo_data.sim.recipe.SOLVER_PATHS`, spelled out so `--help` needs no sim import
# (tests/test_core_cli.py checks the two agree)
SolverPath = Literal["newton", "fused"]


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
        None, "--worlds", help="Ropes simulated at once; default 8 on CPU, 4096 on GPU."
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
    unit_episodes: int = typer.Option(
        None, "--unit-episodes", min=1,
        help="With --ray: episodes per unit of work (what a killed worker redoes); default 4 x "
        "--worlds, at most each actor's share.",
    ),
) -> None:
    """Generate episodes: per transition the grasped segment(s) are lifted, moved by delta,
    lowered and released, then the rope settles and the state is recorded."""
    from dlo_data.sim.generate import check_run_arguments

    local_out = Path(out) if ray is None or not is_url(out) else Path(".")
    check_run_arguments(local_out, episodes, device, worlds)  # before Newton loads
    if ray is not None:
        if solver_path is not None:
            raise typer.BadParameter(
                "not with --ray yet; set path in the recipe's [solver] section instead",
                param_hint="--solver-path")
        _generate_on_ray(recipe, out, episodes, seed, device, worlds, resume, ray, actors,
                         unit_episodes)
        return
    from dlo_data.sim.generate import generate_dataset
    from dlo_data.sim.recipe import load_recipe, with_overrides

    r = load_recipe(recipe)
    if solver_path is not None:
        r = with_overrides(r, [f"solver.path={solver_path}"])
    s = generate_dataset(
        r, Path(out), episodes=episodes, seed=seed, device=device, worlds=worlds, resume=resume,
        commit_interval_s=commit_every,
    )
    verb = "interrupted after" if s.interrupted else "wrote"
    typer.echo(
        f"{verb} {s.episodes_done} episodes ({s.transitions} transitions) in {s.seconds:.0f} s "
        f"on {s.device} with {s.worlds} worlds"
        + (f"; {s.episodes_skipped} already committed" if s.episodes_skipped else "")
        + (f"; {s.regenerated} regenerated" if s.regenerated else "")
    )
    typer.echo(f"data: {s.out.resolve()}")
    if s.interrupted:
        typer.echo(f"continue with: dlo-data generate --recipe {recipe} --out {out} --resume")
    typer.echo(f"look at it:    dlo-data info {out}")
    typer.echo(f"check it:      dlo-data validate {out}")
    if s.interrupted:
        raise typer.Exit(130)


def _generate_on_ray(
    recipe: str, out: str, episodes: int | None, seed: int | None, device: str,
    worlds: int | None, resume: bool, address: str, actors: int | None,
    unit_episodes: int | None,
) -> None:
    from dlo_data.distributed.ray_generate import generate_on_ray

    s = generate_on_ray(
        recipe, out, episodes=episodes, seed=seed, worlds=worlds, device=device,
        address=address, actors=actors, resume=resume, unit_size=unit_episodes,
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
