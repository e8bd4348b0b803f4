"""What `dlo-data info` reports: a dataset summary from the manifest, plus a cheap file check.

The summary reads no shard content; the file check compares each shard's size with the manifest
and reads each Parquet footer (the store's own fast checks), so a truncated or missing shard is
reported in milliseconds. Content (sha256, every rule) is `dlo-data validate`.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from dlo_data.stats import StatsAccumulator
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
    found += [v for v in footer_violations(root, m) if v.file not in named]
    return [str(v) for v in found]


def dataset_info(path: str | Path) -> dict[str, Any]:
    root = Path(path)
    m = load_manifest(root)
    stats = StatsAccumulator.from_dict(m.stats)
    split = stats.split
    n_act = max(sum(split.values()), 1)
    mag = stats.fields["delta_magnitude"]
    parquet = sum(s.parquet.bytes for s in m.shards)
    mcap = sum(s.mcap.bytes for s in m.shards if s.mcap)
    return {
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
        "events": {k: v.get("count", 0) for k, v in m.events.items()},
        "file_problems": file_problems(root, m),
    }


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
    problems = info["file_problems"]
    if problems:
        lines += [f"FILES          {len(problems)} problem(s); the figures above are the "
                  "manifest's, not the files' (dlo-data validate checks everything)"]
        lines += [f"  {p}" for p in problems]
    else:
        lines.append("files          sizes and end markers match the manifest (Parquet footers "
                     "read; content: dlo-data validate)")
    return "\n".join(lines)
