"""`dlo-data generate`: simulate rope episodes with Newton VBD under the paper's action law."""

from __future__ import annotations

from pathlib import Path

import typer


def generate(
    recipe: str = typer.Option(
        "quick", "--recipe", help="Shipped recipe name (quick, forwarddlo) or path to a .toml."
    ),
    out: Path = typer.Option(..., "--out", help="Dataset folder to create (or to resume)."),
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
) -> None:
    """Generate episodes: per transition the grasped segment(s) are lifted, moved by delta,
    lowered and released, then the rope settles and the state is recorded."""
    from dlo_data.sim.generate import generate_dataset
    from dlo_data.sim.recipe import load_recipe

    r = load_recipe(recipe)
    s = generate_dataset(
        r, out, episodes=episodes, seed=seed, device=device, worlds=worlds, resume=resume,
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


def register(app: typer.Typer) -> None:
    app.command("generate")(generate)
