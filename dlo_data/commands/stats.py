"""`dlo-data stats PATH`: per-field statistics of a dataset (manifest's, or recomputed)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

_DIM_NAMES = {"state": "xyz", "delta": "xy", "delta_magnitude": ["|d|"], "displacement": "xyz"}
_UNIT_SCALE = {"state": (1.0, "m"), "delta": (1000.0, "mm"), "delta_magnitude": (1000.0, "mm"),
               "displacement": (1000.0, "mm")}


def stats_report(path: Path, recompute: bool = False, split: str | None = None
                 ) -> dict[str, Any]:
    """The JSON the command prints: counts, action split and per-field summaries (no histograms)."""
    from dlo_data.stats import dataset_stats

    acc = dataset_stats(path, recompute=recompute, split=split)
    fields = {}
    for name, m in acc.fields.items():
        d = m.to_dict()
        fields[name] = {k: d[k] for k in ("count", "mean", "std", "std_raw", "zero_variance",
                                          "min", "max", "quantiles")}
    return {"path": str(path), "recomputed": recompute, "split": split,
            "episodes": acc.episodes,
            "transitions": acc.transitions, "action_split": acc.split,
            "grasp_index_hist": acc.grasp_index_hist.tolist(), "fields": fields}


def format_report(rep: dict[str, Any]) -> str:
    lines = [f"dataset {rep['path']}: {rep['episodes']:,} episodes, {rep['transitions']:,} "
             f"transitions" + (" (recomputed from shards)" if rep["recomputed"] else "")
             + (f" (split {rep['split']}, release statistics)" if rep.get("split") else ""),
             "action split  " + "  ".join(f"{k} {v:,}" for k, v in rep["action_split"].items()),
             ""]
    qs = ("q01", "q50", "q99")
    head = f"{'field':16s}{'dim':>4s}{'unit':>5s}{'mean':>10s}{'std':>10s}{'min':>10s}{'max':>10s}"
    lines.append(head + "".join(f"{q:>10s}" for q in qs) + "  note")
    for name, f in rep["fields"].items():
        scale, unit = _UNIT_SCALE.get(name, (1.0, ""))
        if not f["count"]:
            lines.append(f"{name:16s}  (no values)")
            continue
        for d, dim in enumerate(_DIM_NAMES.get(name, [str(i) for i in range(len(f["mean"]))])):
            vals = [f["mean"][d], f["std_raw"][d], f["min"][d], f["max"][d]] + [
                f["quantiles"].get(q, [float("nan")] * (d + 1))[d] for q in qs]
            note = "zero variance: std guarded to 1" if f["zero_variance"][d] else ""
            lines.append(f"{name:16s}{dim:>4s}{unit:>5s}" + "".join(
                f"{v * scale:10.4f}" for v in vals) + f"  {note}")
    return "\n".join(lines)


def stats_note(path: Path, *, recompute: bool, split: str | None) -> str:
    """Where the figures come from, and what was not checked."""
    if recompute:
        return (f"recomputed from the shards' rows; dlo-data validate {path} checks every rule "
                "of the data")
    where = (f"the release's meta/stats.json (split {split})" if split else
             "the manifest (recorded at each commit)")
    return (f"answered from {where}; the shards were not read: --recompute reads them, "
            f"dlo-data validate {path} checks them")


def stats(
    path: Path = typer.Argument(..., help="Dataset folder (holds manifest.json)."),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON."),
    recompute: bool = typer.Option(False, "--recompute",
                                   help="Compute from the shards instead of the manifest."),
    split: str = typer.Option(None, "--split",
                              help="A release's per-split stats (meta/stats.json), e.g. train."),
) -> None:
    """Mean, std, min, max and quantiles of states, deltas and displacements.

    Zero-variance dimensions are flagged: normalisers divide them by 1, never by ~0.
    """
    rep = stats_report(path, recompute=recompute, split=split)
    note = stats_note(path, recompute=recompute, split=split)
    typer.echo(json.dumps({**rep, "answered_from": note}, indent=2) if as_json
               else format_report(rep) + f"\nnote: {note}")
    if not recompute and not split and (Path(path) / "manifest.json").is_file():
        from dlo_data.info import file_problems
        from dlo_data.store.manifest import load_manifest

        problems = file_problems(Path(path), load_manifest(path))
        if problems:  # these figures come from the manifest; say when the files disagree
            typer.secho(f"warning: {len(problems)} shard file problem(s), e.g. {problems[0]}; "
                        "these are the manifest's statistics (dlo-data validate checks the "
                        "files)", fg="yellow", err=True)
            raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("stats")(stats)
