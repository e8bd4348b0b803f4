"""`dlo-data info` and `dlo-data validate`: look at a dataset without writing anything."""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer


def info(
    path: Path = typer.Argument(..., help="Dataset folder (holds manifest.json)."),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON."),
    physics: bool = typer.Option(
        False, "--physics",
        help="Also read every episode's diagnostics: grasp error, settle times and timeouts, "
             "motion at record time, event details (a pass over the data)."),
) -> None:
    """Summarise a dataset: episodes, transitions, sources, ropes, action split, sizes.

    Answered from the manifest (and the shards' sizes and footers), which is fast for any
    size; the data itself is not read or checked: `dlo-data validate` does that.
    """
    from dlo_data.info import dataset_info, format_info

    data = dataset_info(path, physics=physics)
    read = ("the manifest and every episode's diagnostics (--physics)" if physics else
            "the manifest and the shards' sizes and footers")
    note = (f"answered from {read}; the states and actions were not checked: "
            f"dlo-data validate {path} checks them")
    if as_json:
        typer.echo(json.dumps({**data, "answered_from": note}, indent=2))
    else:
        typer.echo(format_info(data))
        typer.echo(f"note: {note}")
    if data["file_problems"]:
        raise typer.Exit(1)


def validate(
    path: Path = typer.Argument(..., help="Dataset folder to check."),
    as_json: bool = typer.Option(False, "--json", help="Print a machine-readable report."),
    no_mcap: bool = typer.Option(False, "--no-mcap", help="Skip the MCAP agreement check."),
    jobs: int | None = typer.Option(
        None, "--jobs", "-j", min=1,
        help="Shards checked in parallel processes; default: one per CPU core (at most 8)."),
) -> None:
    """Check every rule of a dataset; exit 0 only when all hold.

    Manifest vs files (missing, extra, size, sha256), footers, schema version, column types,
    finite values, step contiguity, action rules, physics sanity, Parquet/MCAP agreement.
    """
    from dlo_data.errors import DloDataError
    from dlo_data.validate import validate_dataset

    # usage errors (exit 2, as info and stats), not a bad dataset
    if Path(path).is_file():
        raise DloDataError(f"{path}: is a file, not a dataset folder")
    if not Path(path).is_dir():
        raise DloDataError(f"{path}: dataset folder does not exist")
    # a manifest.json that is there but not a file is a damaged dataset: validate reports it
    if not os.path.lexists(Path(path) / "manifest.json"):
        raise DloDataError(f"{path}: not a dataset folder (no manifest.json); the dataset "
                           "commands write one at their first commit")
    from dlo_data.heap import keep_freed_memory
    from dlo_data.jobs import resolve_jobs

    keep_freed_memory()
    report = validate_dataset(path, check_mcap=not no_mcap, jobs=resolve_jobs(jobs))
    if as_json:
        typer.echo(json.dumps(report.to_dict(), indent=2))
    else:
        for v in report.violations[:200]:
            typer.echo(str(v))
        if len(report.violations) > 200:
            typer.echo(f"... and {len(report.violations) - 200} more")
        c = report.checked
        verdict = "OK" if report.ok else f"FAILED: {len(report.errors)} violation(s)"
        if report.warnings:
            verdict += f", {len(report.warnings)} warning(s)"
        typer.echo(f"{path}: {verdict} ({c.get('shards', 0)} shards, {c.get('episodes', 0)} "
                   f"episodes, {c.get('transitions', 0)} transitions checked)")
    raise typer.Exit(0 if report.ok else 1)


def register(app: typer.Typer) -> None:
    app.command("info")(info)
    app.command("validate")(validate)
