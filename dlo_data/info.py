"""What `dlo-data info` reports: a dataset summary from the manifest, plus a cheap file check.

The summary reads no shard content; the file check compares each shard's size with the manifest
and reads each Parquet footer (the store's own fast checks), so a truncated or missing shard is
reported in milliseconds. Content (sha256, every rule) is `dlo-data validate`.

`--physics` adds what only the shards hold: how well the simulated grippers reached their
targets, how long ropes took to settle (and how often the settle limit ran out), how much they
still moved when recorded, and the manifest's event details (regenerated episodes and why). It
reads every episode's diagnostics, so it costs a pass over the data.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.errors import DatasetCorruptError
from dlo_data.schema import HANDS
from dlo_data.stats import StatsAccumulator
from dlo_data.store.layout import MANIFEST
from dlo_data.store.manifest import load_manifest


def _disk_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def file_problems(root: Path, m: Any) -> list[str]:
    """Missing shards, sizes that differ from the manifest, unreadable Parquet footers.

    The store's own checks (those `open_dataset` runs by default), without hashing and without
    the stray-file rule, which is `validate`'s business.
    """
    from dlo_data.store.integrity import file_violations, footer_violations

    found = [v for v in file_violations(root, m, hash_files=False)
             if v.rule in ("file_missing", "file_size")]
    named = {v.file for v in found}  # one problem per file: its footer only if its size held
    found += [v for v in footer_violations(root, m)
              if v.file not in named and v.severity == "error"]
    return [str(v) for v in found]


def physics_summary(path: str | Path) -> dict[str, Any]:
    """Grasp accuracy, settling and residual motion from the per-transition diagnostics that
    generation records (`records.DIAGNOSTIC_SHAPES`); a figure none of the episodes recorded
    (real data, for instance) is None. Non-finite values (an idle hand's error) are left out."""
    from dlo_data.store.reader import open_dataset

    ds = open_dataset(path)
    names = [f"{h}_target_error" for h in HANDS] + ["settle_time", "settle_timed_out",
                                                    "max_motion"]
    parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for ep in ds.episodes(diagnostics=True):
        for n in names:
            if n in ep.diagnostics:
                parts[n].append(ep.diagnostics[n].astype(np.float64).ravel())

    def finite(*keys: str) -> np.ndarray:
        arr = np.concatenate([a for k in keys for a in parts[k]] or [np.zeros(0)])
        return arr[np.isfinite(arr)]

    err = finite(*(f"{h}_target_error" for h in HANDS))
    settle, timed_out, motion = (finite("settle_time"), finite("settle_timed_out"),
                                 finite("max_motion"))
    return {
        "grasp_error_mm": None if not err.size else {
            "n": int(err.size), "median": 1e3 * float(np.median(err)),
            "p95": 1e3 * float(np.percentile(err, 95)), "max": 1e3 * float(err.max())},
        "settle_s": None if not settle.size else {
            "n": int(settle.size), "mean": float(settle.mean()),
            "median": float(np.median(settle)), "p90": float(np.percentile(settle, 90)),
            "timed_out_share": float(timed_out.mean()) if timed_out.size else None},
        "max_motion_mm": None if not motion.size else {
            "n": int(motion.size), "median": 1e3 * float(np.median(motion)),
            "max": 1e3 * float(motion.max())},
        "events": ds.manifest.events,
    }


def dataset_info(path: str | Path, *, physics: bool = False) -> dict[str, Any]:
    """The summary `dlo-data info` prints; with `physics`, also `physics_summary` (None when
    the file check found problems: the shards are not read then)."""
    root = Path(path)
    m = load_manifest(root)
    try:  # a malformed block is a problem to report, not a crash (issue 33)
        stats, stats_problem = StatsAccumulator.parse(m.stats, file=MANIFEST), None
    except DatasetCorruptError as exc:
        stats, stats_problem = StatsAccumulator(), str(exc)
    split = stats.split
    n_act = max(sum(split.values()), 1)
    mag = stats.fields["delta_magnitude"]
    parquet = sum(s.parquet.bytes for s in m.shards)
    mcap = sum(s.mcap.bytes for s in m.shards if s.mcap)
    files_bad = file_problems(root, m)
    problems = files_bad + ([f"{stats_problem} (the action split and |delta| above are not "
                             "known)"] if stats_problem else [])
    out = {
        "path": str(root),
        "schema_version": m.schema_version,
        "producer": m.producer,
        "recipe": m.recipe_or_kind,
        "episodes": m.n_episodes,
        "transitions": m.n_transitions,
        "shards": len(m.shards),
        "sources": dict(Counter(m.episodes.source)),
        "ropes": dict(Counter(m.episodes.rope_id)),
        "action_split": {k: {"count": v, "share": v / n_act} for k, v in split.items()},
        "delta_mm": {
            "min": float(mag.minimum[0]) * 1000 if mag.count else None,
            "max": float(mag.maximum[0]) * 1000 if mag.count else None,
            "mean": float(mag.mean[0]) * 1000 if mag.count else None,
        },
        "bytes": {"parquet": parquet, "mcap": mcap, "on_disk": _disk_bytes(root)},
        "bytes_per_transition": parquet / max(m.n_transitions, 1),
        "events": {k: v.get("count", 0) if isinstance(v, dict) else 0
                   for k, v in m.events.items()},
        "file_problems": problems,
    }
    if physics:
        out["physics"] = None if files_bad else physics_summary(root)
    return out


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB"


def format_info(info: dict[str, Any]) -> str:
    lines = [
        f"dataset        {info['path']}",
        f"schema         {info['schema_version']}   producer {info['producer'].get('tool')} "
        f"{info['producer'].get('version')}   recipe/source {info['recipe']}",
        f"episodes       {info['episodes']:,}   transitions {info['transitions']:,}   "
        f"shards {info['shards']}",
        "sources        " + ", ".join(f"{k}: {v:,}" for k, v in info["sources"].items()),
        "ropes          " + ", ".join(f"{k}: {v:,}" for k, v in info["ropes"].items()),
        "action split   " + "   ".join(
            f"{k} {v['count']:,} ({v['share'] * 100:.1f} %)"
            for k, v in info["action_split"].items()
        ),
    ]
    d = info["delta_mm"]
    if d["min"] is not None:
        lines.append(f"|delta|        {d['min']:.2f} .. {d['max']:.2f} mm (mean {d['mean']:.2f})")
    b = info["bytes"]
    lines.append(
        f"size           parquet {_mb(b['parquet'])}, mcap {_mb(b['mcap'])}, on disk "
        f"{_mb(b['on_disk'])}  ({info['bytes_per_transition']:.0f} B/transition in Parquet)"
    )
    if info["events"]:
        lines.append("events         " + ", ".join(f"{k}: {v}" for k, v in info["events"].items()))
    if "physics" in info:
        lines += format_physics(info["physics"])
    problems = info["file_problems"]
    if problems:
        lines += [f"FILES          {len(problems)} problem(s); the figures above are the "
                  "manifest's, not the files' (dlo-data validate checks everything)"]
        lines += [f"  {p}" for p in problems]
    else:
        lines.append("files          sizes and end markers match the manifest (Parquet footers "
                     "read; content: dlo-data validate)")
    return "\n".join(lines)


def format_physics(p: dict[str, Any] | None) -> list[str]:
    """The `--physics` lines of `format_info`."""
    if p is None:
        return ["physics        not read: the shard files have problems (below)"]
    none = "none recorded (not a generated dataset?)"
    g, s, mo = p["grasp_error_mm"], p["settle_s"], p["max_motion_mm"]
    grasp = none if g is None else (f"median {g['median']:.2f} mm  p95 {g['p95']:.2f}  "
                                    f"max {g['max']:.2f}  (n={g['n']:,})")
    settle = none
    if s is not None:
        settle = f"mean {s['mean']:.3f} s  median {s['median']:.3f}  p90 {s['p90']:.3f}"
        if s["timed_out_share"] is not None:
            settle += f"  timed out {100 * s['timed_out_share']:.2f} %"
    motion = none if mo is None else (f"at record: median {mo['median']:.4f} mm  "
                                      f"max {mo['max']:.4f}")
    lines = [f"grasp error    {grasp}", f"settle         {settle}", f"max motion     {motion}"]
    for kind, ev in p["events"].items():
        details = (ev.get("details") or []) if isinstance(ev, dict) else []
        for d in details[:20]:
            what = ", ".join(f"{k} {v}" for k, v in d.items()) if isinstance(d, dict) else str(d)
            lines.append(f"  {kind}: {what}")
        if len(details) > 20:
            lines.append(f"  {kind}: ... and {len(details) - 20} more (--json lists all)")
    return lines
