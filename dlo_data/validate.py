"""Every check `dlo-data validate` runs, each a small named rule.

Rules never raise on bad data: they collect `Violation`s naming the file, episode and step, so a
user sees every problem in one run. Exit status is 0 only when the list is empty.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dlo_data.checks import check_actions, check_finite, check_physics, check_timestamps
from dlo_data.errors import DloDataError
from dlo_data.records import ActionRules
from dlo_data.schema import check_readable, current_schema
from dlo_data.store.integrity import Violation, file_violations
from dlo_data.store.layout import MANIFEST
from dlo_data.store.manifest import Manifest, ShardEntry, load_manifest


@dataclass
class Report:
    path: str
    violations: list[Violation] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=dict)

    @property
    def errors(self) -> list[Violation]:
        return [v for v in self.violations if v.severity == "error"]

    @property
    def warnings(self) -> list[Violation]:
        return [v for v in self.violations if v.severity != "error"]

    @property
    def ok(self) -> bool:
        return not self.errors

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "ok": self.ok, "checked": self.checked,
                "violations": [asdict(v) for v in self.violations]}


def _check_parquet_shard(root: Path, s: ShardEntry, rules: ActionRules) -> Iterator[Violation]:
    import pyarrow.parquet as pq

    path = root / s.parquet.path
    rel = s.parquet.path
    try:
        pf = pq.ParquetFile(path)
    except Exception as exc:
        yield Violation("parquet_footer", f"unreadable Parquet footer ({exc})", rel)
        return
    version = (pf.schema_arrow.metadata or {}).get(b"dlo_data.schema_version", b"").decode()
    try:
        check_readable(version or "?", file=rel)
    except DloDataError as exc:
        yield Violation("schema_version", exc.reason, rel)
        return
    schema = current_schema()
    for f in schema.fields:
        if f.name not in pf.schema_arrow.names:
            if f.nullable:
                continue  # older minor versions may lack optional columns
            yield Violation("column_missing", f"column {f.name!r} is missing", rel)
            continue
        got = pf.schema_arrow.field(f.name).type
        if got != f.arrow_type:
            yield Violation("column_type", f"column {f.name!r} is {got}, expected {f.arrow_type}",
                            rel)
    if pf.metadata.num_rows != s.rows:
        yield Violation("row_count", f"{pf.metadata.num_rows} rows, manifest says {s.rows}", rel)
    try:
        table = pf.read()
    except Exception as exc:
        yield Violation("parquet_data", f"cannot decode data pages ({exc})", rel)
        return
    yield from _check_rows(table, rel, rules)


def _check_rows(table: pa.Table, rel: str, rules: ActionRules) -> Iterator[Violation]:
    from dlo_data.store.arrow_table import fixed_list_view, scalar_view

    try:
        states = fixed_list_view(table.column("state"), (rules.n_segments, 3))
    except Exception as exc:
        yield Violation("state_shape", f"state column is not (70, 3) float32 per row ({exc})", rel)
        return
    eid = scalar_view(table.column("episode_id"))
    step = scalar_view(table.column("step"))
    ts = scalar_view(table.column("timestamp"))
    act = np.stack([scalar_view(table.column(f"{h}_active")) for h in ("left", "right")], 1)
    idx = np.stack([scalar_view(table.column(f"{h}_index")) for h in ("left", "right")], 1)
    dl = np.stack([fixed_list_view(table.column(f"{h}_delta"), (2,)) for h in ("left", "right")], 1)
    valid = (scalar_view(table.column("has_action")).astype(bool)  # a release's rows have
             if "has_action" in table.column_names  # no nulls (dlo_data/release/rows.py)
             else np.asarray(table.column("left_active").is_valid()))
    starts = np.flatnonzero(np.r_[True, eid[1:] != eid[:-1]])
    ends = np.r_[starts[1:], len(eid)]
    seen: set[int] = set()
    for a, b in zip(starts, ends):
        e = int(eid[a])
        if e in seen:
            yield Violation("episode_continuity", "episode rows are split within the shard", rel, e)
        seen.add(e)
        if not np.array_equal(step[a:b], np.arange(b - a)):
            bad = int(np.flatnonzero(step[a:b] != np.arange(b - a))[0])
            yield Violation("step_contiguity", f"step {int(step[a + bad])} found where step "
                            f"{bad} was expected", rel, e, bad)
            continue
        if b - a < 2:
            yield Violation("episode_length", "episode has no transition", rel, e)
            continue
        if valid[b - 1] or not valid[a : b - 1].all():
            yield Violation("action_rows", "actions must be present on every row but the last",
                            rel, e)
        for p in check_finite(states[a:b], dl[a : b - 1]):
            yield Violation(p.rule, p.message, rel, e, p.step)
        for p in check_actions(act[a : b - 1], idx[a : b - 1], dl[a : b - 1], rules):
            yield Violation(p.rule, p.message, rel, e, p.step)
        for p in check_physics(states[a:b], rules):
            yield Violation(p.rule, p.message, rel, e, p.step)
        for p in check_timestamps(ts[a:b]):
            yield Violation(p.rule, p.message, rel, e, p.step)


def _check_index(root: Path, m: Manifest) -> Iterator[Violation]:
    """The episode index agrees with the shards' contents and has no duplicates."""
    import pyarrow.parquet as pq

    ids = m.episodes.id
    if len(set(ids)) != len(ids):
        dup = sorted({e for e in ids if ids.count(e) > 1})[:5]
        yield Violation("duplicate_episode", f"episode ids listed twice: {dup}", MANIFEST)
    by_shard: dict[int, list[int]] = {}
    for i, sid in enumerate(m.episodes.shard):
        by_shard.setdefault(sid, []).append(i)
    for s in m.shards:
        p = root / s.parquet.path
        if not p.exists():
            continue
        try:
            col = pq.read_table(p, columns=["episode_id"]).column("episode_id").to_numpy()
        except Exception:
            continue  # reported by the shard rule
        rows = by_shard.get(s.id, [])
        if len(rows) != s.episodes:
            yield Violation("episode_index", f"index lists {len(rows)} episodes, shard entry "
                            f"says {s.episodes}", s.parquet.path)
        for i in rows:
            e, r, n = m.episodes.id[i], m.episodes.row[i], m.episodes.rows[i]
            if r + n > len(col) or not (col[r : r + n] == e).all():
                yield Violation("episode_index", f"rows {r}..{r + n} of the shard are not "
                                "this episode", s.parquet.path, e)


def _check_mcap(root: Path, s: ShardEntry, n_seg: int) -> Iterator[Violation]:
    """MCAP readable (CRCs) and holding exactly the Parquet states."""
    import pyarrow.parquet as pq

    from dlo_data.store.arrow_table import fixed_list_view, scalar_view
    from dlo_data.store.mcap_shard import iter_mcap_states

    if s.mcap is None or not (root / s.mcap.path).exists():
        return
    try:
        t = pq.read_table(root / s.parquet.path, columns=["episode_id", "step", "state"])
        states = fixed_list_view(t.column("state"), (n_seg, 3))
        keys = list(zip(scalar_view(t.column("episode_id")).tolist(),
                        scalar_view(t.column("step")).tolist()))
    except Exception:
        return  # reported by the Parquet rule
    where = {k: i for i, k in enumerate(keys)}
    seen = 0
    try:
        for e, st, pts in iter_mcap_states(root / s.mcap.path):
            i = where.get((e, st))
            if i is None:
                yield Violation("mcap_agreement", "state not in the Parquet shard", s.mcap.path,
                                e, st)
                continue
            seen += 1
            if pts.shape != states[i].shape or not np.array_equal(pts, states[i]):
                yield Violation("mcap_agreement", "state differs from the Parquet shard",
                                s.mcap.path, e, st)
    except DloDataError as exc:
        yield Violation("mcap_readable", exc.reason, s.mcap.path)
        return
    if seen != len(keys):
        yield Violation("mcap_agreement", f"{seen} states in MCAP, {len(keys)} in Parquet",
                        s.mcap.path)


def validate_dataset(path: str | Path, *, check_mcap: bool = True) -> Report:
    root = Path(path)
    report = Report(str(root))
    try:
        m = load_manifest(root)
    except DloDataError as exc:
        report.violations.append(Violation("manifest", exc.reason, exc.file or str(root)))
        return report
    rules = ActionRules.from_dict(m.rules)
    v = report.violations
    v += file_violations(root, m, hash_files=True)
    for s in m.shards:
        if (root / s.parquet.path).exists():
            v += _check_parquet_shard(root, s, rules)
        if check_mcap:
            v += _check_mcap(root, s, rules.n_segments)
    v += _check_index(root, m)
    report.checked = {"shards": len(m.shards), "episodes": m.n_episodes,
                      "transitions": m.n_transitions}
    return report
