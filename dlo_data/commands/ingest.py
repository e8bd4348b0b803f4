"""`dlo-data ingest`: turn real recordings into a validated dataset through the store."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import typer

if TYPE_CHECKING:
    from dlo_data.ingest.pipeline import RecordingOutcome

# The ingest registries (`ingest.formats.FORMATS`, `rope_profile.UNITS` and `SOURCES`), spelled
# out so `--help` imports no reader; tests/test_core_cli.py checks that they agree.
Format = Literal["auto", "tuples", "rgbd", "aloha-hdf5", "lerobot", "rosbag", "states"]
Units = Literal["m", "cm", "mm"]
SourceKind = Literal["real", "sim"]
MeasuredBy = Literal["perception", "motion-capture", "simulation"]

SHOW_REJECTIONS = 3  # rejection reasons printed per recording (all are counted in the table)

def ingest(
    src: Path = typer.Argument(..., help="Recording folder or file (layout given by --format)."),
    fmt: Format = typer.Option(
        "auto", "--format", "-f", help="Recording layout; auto detects it from SRC.",
    ),
    out: str = typer.Option(
        ..., "--out", "-o",
        help="New (or empty) dataset folder to write; an existing dataset only with --resume."),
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
    rope_profile: Path | None = typer.Option(
        None, "--rope-profile",
        help="TOML/JSON rope profile (units, resample, z_offset, source, rules, action bounds, "
             "action_hook; "
             "see docs/ingest.md); the options below override its keys.",
    ),
    units: Units | None = typer.Option(
        None, "--units", help="Unit of lengths in the recording (default m)."),
    resample: bool | None = typer.Option(
        None, "--resample/--no-resample",
        help="Resample any recorded point count to 70 points by arc length."),
    z_offset: float | None = typer.Option(
        None, "--z-offset", help="Metres added to every recorded height (table height fix)."),
    source_kind: SourceKind | None = typer.Option(
        None, "--source", help="Mark the episodes as real (default) or sim."),
    measured_by: MeasuredBy | None = typer.Option(
        None, "--measured-by",
        help="How the recorded states were measured (the release card says so)."),
    segment_length: float | None = typer.Option(
        None, "--segment-length", help="Rule: this rope's point spacing in metres (0.01)."),
    spacing_tolerance: float | None = typer.Option(
        None, "--spacing-tolerance", help="Rule: relative spacing tolerance (0.5 for ingest)."),
    workspace: float | None = typer.Option(
        None, "--workspace", help="Rule: workspace radius in metres (5)."),
    table_z_min: float | None = typer.Option(
        None, "--table-z-min", help="Rule: lowest allowed point height in metres (-0.001)."),
    max_move: float | None = typer.Option(
        None, "--max-move",
        help="Action bound: longest in-plane move of a grasped segment in metres (0.25)."),
    target_xy_max: float | None = typer.Option(
        None, "--target-xy-max",
        help="Action bound: largest |x|, |y| of a commanded target in metres (1.0)."),
    target_z_min: float | None = typer.Option(
        None, "--target-z-min", help="Action bound: lowest target height in metres (-0.05)."),
    target_z_max: float | None = typer.Option(
        None, "--target-z-max", help="Action bound: highest target height in metres (0.5)."),
    states_key: str | None = typer.Option(
        None, "--states-key", help="--format states: the (T+1, N, 3) states array (states)."),
    actions_key: str | None = typer.Option(
        None, "--actions-key",
        help="--format states: the action array an --action-hook maps (actions)."),
    states_columns: str | None = typer.Option(
        None, "--states-columns",
        help="--format states: columns START:STOP of a (T+1, C) row array that hold the "
             "points, x y z each (e.g. 1:31)."),
    timestamps_key: str | None = typer.Option(
        None, "--timestamps-key", help="--format states: the (T+1,) times in s (timestamps)."),
    action_hook: str | None = typer.Option(
        None, "--action-hook",
        help="module:function (or file.py:function) mapping a recording's own action fields "
             "to the rope action (tuples, rgbd, states); see dlo_data/ingest/action_hook.py.",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    no_progress: bool = typer.Option(False, "--no-progress", help="Hide the progress bar."),
) -> None:
    """Ingest real recordings (frames go through perception) into a dataset at OUT.

    A bad recording is reported and skipped (--strict stops at the first); nothing is ever
    half-written. Ends with a summary: recordings, episodes, transitions, frames rejected by reason.
    """
    from dlo_data.out_folder import check_dataset_out, check_no_live_writer

    # before any recording is read: the output-folder rule, a live writer, the extras
    check_no_live_writer(Path(out))  # a live writer is named first: --resume would not help
    check_dataset_out(out, resume=resume)
    _require_extras(src, fmt, ray)
    out_path = Path(out)
    from tqdm import tqdm

    from dlo_data.ingest.pipeline import ingest as run_ingest
    from dlo_data.ingest.rope_profile import RopeProfile

    profile = RopeProfile.load(rope_profile) if rope_profile is not None else RopeProfile()
    profile = profile.with_options(
        units=units, resample=resample, z_offset=z_offset, source=source_kind,
        measured_by=measured_by, segment_length=segment_length, spacing_tolerance=spacing_tolerance,
        workspace_radius=workspace, table_z_min=table_z_min, max_move=max_move,
        target_xy_max=target_xy_max, target_z_min=target_z_min, target_z_max=target_z_max,
        action_hook=action_hook, states_key=states_key, actions_key=actions_key,
        timestamps_key=timestamps_key, states_columns=states_columns)
    bar: list[tqdm] = []

    def on_start(n: int) -> None:
        bar.append(tqdm(total=n, unit="rec", desc="ingest", disable=no_progress or None))

    def say(line: str) -> None:
        if bar and not bar[0].disable:
            bar[0].write(line, file=sys.stderr)
        else:
            typer.echo(line, err=True)

    def progress(outcome: RecordingOutcome) -> None:
        if bar:
            bar[0].update(1)
        for line in recording_report(outcome):
            say(line)

    executor = None
    if ray is not None:
        from dlo_data.distributed.ray_ingest import ray_executor

        executor = ray_executor(ray)
    try:
        summary = run_ingest(
            src, out_path, fmt=fmt, perception=perception, rope=rope, strict=strict,
            workers=workers, progress=progress, on_start=on_start, executor=executor,
            resume=resume, commit_every_s=commit_every, profile=profile,
        )
    finally:
        if bar:
            bar[0].close()
    if as_json:
        typer.echo(json.dumps(summary.to_dict(), indent=2))
    else:
        typer.echo(summary.table())
    if summary.episodes == 0 and summary.resumed == 0:
        typer.echo(f"{out}: nothing ingested: no recording gave an episode (reasons above)",
                   err=True)
        raise typer.Exit(2)


def _require_extras(src: Path, fmt: str, ray: str | None) -> None:
    """The extra a layout reads with, asked before the first recording (without it, rgbd
    reported every recording as bad: "cannot read (ModuleNotFoundError ...)")."""
    from dlo_data.commands.extras import FORMAT_MODULES, require
    from dlo_data.errors import DloDataError

    if ray is not None:
        require("ingest", "ray", why=" --ray")
    if fmt == "auto":
        from dlo_data.ingest.formats import detect_format

        try:
            fmt = detect_format(src)
        except DloDataError:
            return  # the pipeline says what is wrong with SRC, in its own words
    if fmt in FORMAT_MODULES:
        require("ingest", *FORMAT_MODULES[fmt], why=f" --format {fmt}")


def recording_report(outcome: RecordingOutcome, first: int = SHOW_REJECTIONS) -> list[str]:
    """The lines printed for one recording: why it was skipped, or its first few rejections."""
    rid = outcome.recording.recording_id
    if outcome.error is not None:
        return [f"skipped {rid}: {outcome.error}"]
    rej = outcome.rejections
    if not rej:
        return []
    lines = [f"{rid}: {len(rej)} rejected" + (f", {len(outcome.episodes)} episodes kept"
                                              if outcome.episodes else ", nothing kept")]
    lines += [f"  rejected ({r.reason}) {r}" for r in rej[:first]]
    if len(rej) > first:
        lines.append(f"  ... and {len(rej) - first} more")
    return lines


def register(app: typer.Typer) -> None:
    app.command("ingest")(ingest)
