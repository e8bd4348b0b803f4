"""`dlo-data release`, `verify`, `export`, `view` and `plot`: publishing and looking at datasets.

Thin commands over `dlo_data.release`, `dlo_data.export` and `dlo_data.views`; heavy imports
(matplotlib, datasets, huggingface_hub) happen inside the functions.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import typer

GroupRealBy = Literal["run", "episode"]
ExportFormat = Literal["lerobot"]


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
    group_real_by: GroupRealBy = typer.Option(
        "run", "--group-real-by",
        help="run: episodes of one real run/recording stay in one split (one run: all in "
             "train); episode: split real data by episode (correlated episodes, optimistic "
             "held-out scores)."),
    no_mcap: bool = typer.Option(False, "--no-mcap", help="Leave the MCAP twins out."),
    no_figures: bool = typer.Option(False, "--no-figures", help="Skip the card figures."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing release."),
    push: str | None = typer.Option(None, "--push", help="Upload to this Hub dataset repo id."),
    private: bool = typer.Option(False, "--private", help="Create the Hub repo private."),
    jobs: int | None = typer.Option(
        None, "--jobs", "-j", min=1,
        help="Processes writing and verifying shards; default: one per CPU core (at most 8). "
             "The release is the same bytes for any number."),
    shard_mb: float = typer.Option(
        128.0, "--shard-mb", min=1.0, help="Target size of one shard's rows, in MB."),
) -> None:
    """Combine dataset folders into a release: splits, HF layout, card, figures, checksums.

    The release is built beside --out and verified before it takes that name (a release that
    fails its check leaves nothing); with --push it is then uploaded (resumable).
    """
    from dlo_data.commands.extras import require

    # the card's YAML front matter is read back by the release's own verify: without pyyaml the
    # whole release was built, then refused (a deep ModuleNotFoundError), even with --no-figures
    if no_figures:
        require("release", "yaml", why=" (the dataset card's YAML front matter)")
    else:
        require("release", "matplotlib", "yaml",
                why=" (matplotlib: its card figures, --no-figures skips them; pyyaml: the card)")
    if push:
        require("release", "huggingface_hub", why=" --push")
    from dlo_data.release.build import ReleaseOptions, build_release

    opts = ReleaseOptions(
        name=name, version=version, pretty_name=pretty_name, license=license,
        test_share=test_share, val_share=val_share, seed=seed, group_real_by=group_real_by,
        mcap=not no_mcap, figures=not no_figures, overwrite=overwrite, repo_id=push,
        jobs=jobs or 0, target_shard_bytes=int(shard_mb * (1 << 20)))
    from dlo_data.heap import keep_freed_memory
    from dlo_data.out_folder import check_replaceable_out
    from dlo_data.store.manifest import is_release_folder

    # before any source is read
    check_replaceable_out(out, overwrite=overwrite, is_ours=is_release_folder(out),
                          what="release")
    keep_freed_memory()
    m = build_release(sources, out, opts)
    from dlo_data.release.block import release_info

    rel = release_info(m)
    splits = rel.splits
    typer.echo(f"release {name} {version}: {m.n_episodes:,} episodes, {m.n_transitions:,} "
               f"transitions -> {out}")
    for w in rel.split_warnings:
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
    path: Path = typer.Argument(..., help="Release folder (or, with --resimulate, a dataset)."),
    as_json: bool = typer.Option(False, "--json", help="Print a machine-readable report."),
    no_mcap: bool = typer.Option(False, "--no-mcap", help="Skip the MCAP agreement check."),
    resimulate: int = typer.Option(
        0, "--resimulate", min=0,
        help="Also re-run K random generated episodes from the manifest's recipe and seeds and "
             "compare them with the stored states (needs the sim extra)."),
    device: str = typer.Option("cpu", "--device", help="Device for --resimulate: cpu, cuda:N."),
    worlds: int | None = typer.Option(None, "--worlds", help="Worlds per batch (--resimulate)."),
    tolerance_mm: float = typer.Option(
        1.0, "--tolerance-mm", min=0.0,
        help="Largest state difference that passes --resimulate, in mm (bit-identical is "
             "reported separately)."),
    pick_seed: int = typer.Option(0, "--pick-seed", help="Seed of the episode draw."),
    jobs: int | None = typer.Option(
        None, "--jobs", "-j", min=1,
        help="Processes hashing files and checking shards; default: one per CPU core (at most "
             "8)."),
    full: bool = typer.Option(
        False, "--full",
        help="Run every check even when this installation already verified these exact "
             "bytes in full (the default then hashes every file and reports that verification)."),
) -> None:
    """Check a release: checksums, manifest, every dataset rule, card metadata vs the files.

    With --resimulate K, K random generated episodes are simulated again from the recipe and
    seeds recorded in the manifest and compared with what is stored: anyone can check that a
    published dataset is what its recipe makes. A plain generated dataset (not a release) gets
    `validate`'s checks instead of the release checks.
    """
    from dlo_data.errors import DloDataError
    from dlo_data.heap import keep_freed_memory
    from dlo_data.jobs import resolve_jobs
    from dlo_data.release.verify import verify_release
    from dlo_data.store.manifest import is_release_folder

    # usage errors (exit 2, as validate), not a failed release: there is nothing to check
    if Path(path).is_file():
        raise DloDataError(f"{path}: is a file, not a release folder")
    if not Path(path).is_dir():
        raise DloDataError(f"{path}: release folder does not exist")
    if not any((Path(path) / name).exists() for name in ("checksums.sha256", "manifest.json")):
        raise DloDataError(f"{path}: not a release folder (no checksums.sha256, no "
                           f"manifest.json); `dlo-data release SRC --out {path}` builds one")
    keep_freed_memory()
    n_jobs = resolve_jobs(jobs)
    if resimulate:  # argument errors before anything slow
        from dlo_data.commands.extras import require
        from dlo_data.sim.generate import check_device_arguments

        check_device_arguments(device, worlds)
        require("verify", "newton", "warp", why=" --resimulate")
    if (not resimulate and (Path(path) / "manifest.json").is_file()
            and not (Path(path) / "checksums.sha256").exists() and not is_release_folder(path)):
        # a plain dataset is not a broken release: a usage error that names the right command
        raise DloDataError(f"{path}: a dataset, not a release; `dlo-data validate {path}` "
                           f"checks it, `dlo-data release {path} --out REL` builds a release, "
                           "and `--resimulate K` re-runs its episodes")
    if resimulate and not is_release_folder(path):  # bounded: a 100,000-deep one is not
        from dlo_data.validate import validate_dataset

        vr = validate_dataset(path, check_mcap=not no_mcap, jobs=n_jobs)
        errors, warnings = [str(v) for v in vr.errors], [str(v) for v in vr.warnings]
        checked = vr.checked
        payload: dict = {"validate": vr.to_dict()}
        summary = f"{len(errors)} error(s)" if errors else ""
    else:
        from dlo_data.commands.extras import require

        require("verify", "yaml", why=" (a release's dataset card is YAML)")
        report = verify_release(path, check_mcap=not no_mcap, jobs=n_jobs, full=full)
        errors, warnings, checked = report.errors, report.warnings, report.checked
        payload = report.to_dict()
        summary = report.summary()
    resim = None
    if resimulate:
        from dlo_data.sim.resimulate import resimulate as run_resimulation

        if not as_json:
            typer.echo(f"re-simulating {resimulate} episode(s) on {device} ...")
        resim = run_resimulation(path, resimulate, device=device, worlds=worlds,
                                 pick_seed=pick_seed, tolerance_m=tolerance_mm / 1000.0,
                                 progress=not as_json)
        payload["resimulate"] = resim.to_dict()
    ok = not errors and (resim is None or resim.ok)
    if as_json:
        typer.echo(json.dumps(payload, indent=2))
    else:
        for e in errors[:20]:
            typer.echo(f"error: {e}")
        if len(errors) > 20:
            typer.echo(f"... {len(errors) - 20} more error(s) (--json lists all)")
        for w in warnings[:50]:
            typer.echo(f"warning: {w}")
        if resim is not None:
            _echo_resimulation(resim)
        problems = ([summary] if errors else []) + (
            ["re-simulation differs"] if resim is not None and not resim.ok else [])
        verdict = "OK" if ok else "FAILED: " + ", ".join(problems)
        files = (f"{checked['files']} files" if "files" in checked
                 else f"{checked.get('shards', 0)} shards")
        reused = checked.get("reused")
        if ok and isinstance(reused, dict):
            typer.echo(f"every file hashed: the same bytes {reused.get('by')} "
                       f"verified in full at {reused.get('verified_at')}; its deep checks are "
                       "not repeated (--full repeats them)")
        typer.echo(f"{path}: {verdict} ({files}, {checked.get('episodes', 0)} episodes, "
                   f"{checked.get('transitions', 0)} transitions)")
    raise typer.Exit(0 if ok else 1)


def _echo_resimulation(resim) -> None:  # noqa: ANN001 - ResimulationReport, imported lazily
    same = "same device as recorded" if resim.same_device else (
        f"recorded on {resim.recorded_device or 'an unknown device'}")
    identical = sum(e.identical for e in resim.episodes)
    worst = max((e.max_abs_diff_m for e in resim.episodes), default=0.0)
    typer.echo(f"re-simulated {len(resim.episodes)} episode(s) on {resim.device} ({same}, "
               f"{resim.solver_path} path) in {resim.seconds:.0f} s: {identical} bit-identical, "
               f"largest state difference {worst * 1e3:.4f} mm (tolerance "
               f"{resim.tolerance_m * 1e3:g} mm)")
    for e in resim.episodes:
        if not e.ok(resim.tolerance_m):
            why = e.problem or ("actions differ" if not e.actions_equal else
                                f"states differ by {e.max_abs_diff_m * 1e3:.4f} mm")
            typer.echo(f"error: episode {e.episode} (generated as {e.original_episode}, "
                       f"attempt {e.attempt}): {why}")


def export(
    src: Path = typer.Argument(..., help="Dataset or release folder."),
    fmt: ExportFormat = typer.Option("lerobot", "--format", "-f", help="Export format."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write."),
    fps: int = typer.Option(1, "--fps", help="Frame rate written to info.json (1 step = 1 frame)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing export."),
) -> None:
    """Export a dataset to another layout (LeRobot v3)."""
    from dlo_data.export.lerobot import INFO_PATH, export_lerobot
    from dlo_data.out_folder import check_replaceable_out

    check_replaceable_out(out, overwrite=overwrite, is_ours=(out / INFO_PATH).is_file(),
                          what="LeRobot export")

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
    from dlo_data.commands.extras import require

    require("view", "matplotlib")
    from dlo_data.views.episode import view_episode

    target = out or Path(f"episode-{episode}.png")
    view_episode(path, episode, target)
    typer.echo(f"wrote {target}")


def plot(
    path: Path = typer.Argument(..., help="Dataset or release folder."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for the PNG figures."),
) -> None:
    """Write the card figures: action split, |delta| and grasp-index histograms, examples."""
    from dlo_data.commands.extras import require

    require("plot", "matplotlib")
    from dlo_data.views.figures import write_card_figures

    for p in write_card_figures(path, out):
        typer.echo(f"wrote {p}")


def register(app: typer.Typer) -> None:
    app.command("release")(release)
    app.command("verify")(verify)
    app.command("export")(export)
    app.command("view")(view)
    app.command("plot")(plot)
