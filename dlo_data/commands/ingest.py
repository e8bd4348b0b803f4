"""`dlo-data ingest`: turn real recordings into a validated dataset through the store."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def ingest(
    src: Path = typer.Argument(..., help="Recording folder or file (layout given by --format)."),
    fmt: str = typer.Option(
        "auto", "--format", "-f",
        help="tuples, rgbd, aloha-hdf5, lerobot, rosbag, or auto (detect from SRC).",
    ),
    out: Path = typer.Option(..., "--out", "-o", help="New dataset folder to write."),
    perception: str = typer.Option(
        "default", "--perception", help="Perception profile name (perception/*.toml) or path."
    ),
    strict: bool = typer.Option(
        False, "--strict", help="Stop at the first bad recording or frame instead of skipping."
    ),
    workers: int = typer.Option(1, "--workers", "-j", min=1, help="Recordings read in parallel."),
    rope: str | None = typer.Option(
        None, "--rope", help="Rope name stored as rope_id (overrides what the recording says)."
    ),
    ray: str | None = typer.Option(
        None, "--ray", help="Read recordings as Ray tasks: 'local', 'auto' or a cluster address.",
    ),
    resume: bool = typer.Option(
        False, "--resume",
        help="Finish an interrupted ingest into OUT: recordings already committed are skipped.",
    ),
    commit_every: float = typer.Option(
        10.0, "--commit-every", min=0.0,
        help="Commit between recordings once this many seconds passed since the last commit "
             "(0: after every recording); a kill loses at most the recordings since then.",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    no_progress: bool = typer.Option(False, "--no-progress", help="Hide the progress bar."),
) -> None:
    """Ingest real recordings (frames go through perception) into a dataset at OUT.

    A bad recording is reported and skipped (--strict stops at the first); nothing is ever
    half-written. Ends with a summary: recordings, episodes, transitions, frames rejected by reason.
    """
    from tqdm import tqdm

    from dlo_data.ingest.pipeline import RecordingOutcome
    from dlo_data.ingest.pipeline import ingest as run_ingest

    bar: list[tqdm] = []

    def on_start(n: int) -> None:
        bar.append(tqdm(total=n, unit="rec", desc="ingest", disable=no_progress or None))

    def progress(outcome: RecordingOutcome) -> None:
        if bar:
            bar[0].update(1)
            if outcome.error is not None and not bar[0].disable:
                bar[0].write(f"skipped: {outcome.error}")

    try:
        summary = run_ingest(
            src, out, fmt=fmt, perception=perception, rope=rope, strict=strict,
            workers=workers, progress=progress, on_start=on_start, ray_address=ray,
            resume=resume, commit_every_s=commit_every,
        )
    finally:
        if bar:
            bar[0].close()
    if as_json:
        typer.echo(json.dumps(summary.to_dict(), indent=2))
    else:
        typer.echo(summary.table())
    if summary.recordings_ok == 0:
        raise typer.Exit(2)


def register(app: typer.Typer) -> None:
    app.command("ingest")(ingest)
