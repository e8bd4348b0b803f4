"""`dlo-data release`, `verify`, `export`, `view` and `plot`: publishing and looking at datasets.

Thin commands over `dlo_data.release`, `dlo_data.export` and `dlo_data.views`; heavy imports
(matplotlib, datasets, huggingface_hub) happen inside the functions.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from dlo_data.errors import DloDataError


def release(
    sources: list[Path] = typer.Argument(..., help="Dataset folders (sim and real) to combine."),
    out: Path = typer.Option(..., "--out", "-o", help="Release folder to create."),
    name: str = typer.Option("dlo-rope-dynamics", "--name", help="Release name (repo name)."),
    version: str = typer.Option("1.0.0", "--version", help="Release version."),
    pretty_name: str | None = typer.Option(None, "--pretty-name", help="Title on the card."),
    license: str = typer.Option("cc-by-4.0", "--license", help="SPDX-style license id."),
    test_share: float = typer.Option(0.10, "--test-share", help="Share of episodes in test."),
    val_share: float = typer.Option(0.05, "--val-share", help="Share in validation."),
    seed: int = typer.Option(0, "--seed", help="Seed of the split assignment."),
    group_real_by: str = typer.Option(
        "run", "--group-real-by",
        help="run: episodes of one real run/recording stay in one split (one run: all in "
             "train); episode: split real data by episode (correlated episodes, optimistic "
             "held-out scores)."),
    no_mcap: bool = typer.Option(False, "--no-mcap", help="Leave the MCAP twins out."),
    no_figures: bool = typer.Option(False, "--no-figures", help="Skip the card figures."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing release."),
    push: str | None = typer.Option(None, "--push", help="Upload to this Hub dataset repo id."),
    private: bool = typer.Option(False, "--private", help="Create the Hub repo private."),
) -> None:
    """Combine dataset folders into a release: splits, HF layout, card, figures, checksums.

    The release is built beside --out and verified before it takes that name (a release that
    fails its check leaves nothing); with --push it is then uploaded (resumable).
    """
    from dlo_data.release.build import ReleaseOptions, build_release

    if group_real_by not in ("run", "episode"):
        raise DloDataError(f"--group-real-by must be 'run' or 'episode', not {group_real_by!r}")
    opts = ReleaseOptions(
        name=name, version=version, pretty_name=pretty_name, license=license,
        test_share=test_share, val_share=val_share, seed=seed, group_real_by=group_real_by,
        mcap=not no_mcap, figures=not no_figures, overwrite=overwrite, repo_id=push)
    from dlo_data.outputs import check_output_folder

    check_output_folder(out)  # before any source is read
    m = build_release(sources, out, opts)
    splits = m.source["release"]["splits"]
    typer.echo(f"release {name} {version}: {m.n_episodes:,} episodes, {m.n_transitions:,} "
               f"transitions -> {out}")
    for w in m.source["release"].get("split_warnings", []):
        typer.secho(f"  warning: {w}", fg="yellow", err=True)
    for config, by_split in splits.items():
        parts = ", ".join(f"{s} {d['episodes']:,} ep / {d['transitions']:,} tr"
                          for s, d in by_split.items())
        typer.echo(f"  {config:5s} {parts}")
    from dlo_data.release.checksums import read_checksums

    typer.echo(f"  verified: {len(read_checksums(out))} files")
    if push:
        from dlo_data.release.push import push_release

        url = push_release(out, push, private=private, verify=False)
        typer.echo(f"  pushed: {url}")


def verify(
    path: Path = typer.Argument(..., help="Release folder."),
    as_json: bool = typer.Option(False, "--json", help="Print a machine-readable report."),
    no_mcap: bool = typer.Option(False, "--no-mcap", help="Skip the MCAP agreement check."),
) -> None:
    """Check a release: checksums, manifest, every dataset rule, card metadata vs the files."""
    from dlo_data.release.verify import verify_release

    report = verify_release(path, check_mcap=not no_mcap)
    if as_json:
        typer.echo(json.dumps(report.to_dict(), indent=2))
    else:
        for e in report.errors[:20]:
            typer.echo(f"error: {e}")
        if len(report.errors) > 20:
            typer.echo(f"... {len(report.errors) - 20} more error(s) (--json lists all)")
        for w in report.warnings[:50]:
            typer.echo(f"warning: {w}")
        c = report.checked
        verdict = "OK" if report.ok else f"FAILED: {report.summary()}"
        typer.echo(f"{path}: {verdict} ({c.get('files', 0)} files, {c.get('episodes', 0)} "
                   f"episodes, {c.get('transitions', 0)} transitions)")
    raise typer.Exit(0 if report.ok else 1)


def export(
    src: Path = typer.Argument(..., help="Dataset or release folder."),
    fmt: str = typer.Option("lerobot", "--format", "-f", help="Export format: lerobot."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write."),
    fps: int = typer.Option(1, "--fps", help="Frame rate written to info.json (1 step = 1 frame)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing export."),
) -> None:
    """Export a dataset to another layout (LeRobot v3)."""
    if fmt != "lerobot":
        raise DloDataError(f"unknown export format {fmt!r}; available: lerobot")
    from dlo_data.export.lerobot import export_lerobot

    info = export_lerobot(src, out, fps=fps, overwrite=overwrite)
    typer.echo(f"lerobot v3: {info['total_episodes']:,} episodes, {info['total_frames']:,} "
               f"frames -> {out}")


def view(
    path: Path = typer.Argument(..., help="Dataset or release folder."),
    episode: int = typer.Option(..., "--episode", "-e", help="Episode id to draw."),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Image to write: .png (all steps), .gif or .mp4 (animated)."),
) -> None:
    """Draw one episode: rope states over time, grasp points, commanded deltas per hand."""
    from dlo_data.views.episode import view_episode

    target = out or Path(f"episode-{episode}.png")
    view_episode(path, episode, target)
    typer.echo(f"wrote {target}")


def plot(
    path: Path = typer.Argument(..., help="Dataset or release folder."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for the PNG figures."),
) -> None:
    """Write the card figures: action split, |delta| and grasp-index histograms, examples."""
    from dlo_data.views.figures import write_card_figures

    for p in write_card_figures(path, out):
        typer.echo(f"wrote {p}")


def register(app: typer.Typer) -> None:
    app.command("release")(release)
    app.command("verify")(verify)
    app.command("export")(export)
    app.command("view")(view)
    app.command("plot")(plot)
