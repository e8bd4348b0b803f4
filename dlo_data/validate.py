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
from dlo_data.errors import DloDataError, SchemaVersionError
from dlo_data.records import ActionRules
from dlo_data.schema import current_schema
from dlo_data.stats import StatsAccumulator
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


def _check_parquet_shard(root: Path, s: ShardEntry, rules: ActionRules,
                         acc: StatsAccumulator,
                         rules_of: dict[int, ActionRules] | None = None) -> Iterator[Violation]:
    from dlo_data.store.parquet_shard import ShardOpenError, open_checked_shard

    path = root / s.parquet.path
    rel = s.parquet.path
    try:  # footer CRC-32 is the file rules' job (store/integrity.py): not checked twice here
        pf = open_checked_shard(path, name=rel)
    except SchemaVersionError as exc:
        yield Violation("schema_version", exc.reason, rel)
        return
    except ShardOpenError as exc:
        yield Violation(exc.rule, exc.reason, rel)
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
    from dlo_data.store.parquet_shard import read_row_groups

    try:  # each row group checked against its CRC-32 before decoding: damage is named, not read
        table = pa.concat_tables(read_row_groups(path, footer_crc32=s.footer_crc32))
    except DloDataError as exc:
        yield Violation("parquet_data", exc.reason, rel)
        return
    except Exception as exc:
        yield Violation("parquet_data", f"cannot decode data pages ({exc})", rel)
        return
    yield from _check_rows(table, rel, rules, acc, rules_of)


def _check_rows(table: pa.Table, rel: str, rules: ActionRules,
                acc: StatsAccumulator | None = None,
                rules_of: dict[int, ActionRules] | None = None) -> Iterator[Violation]:
    """Every rule on every episode of one shard; `rules_of` gives an episode its own source's
    rules (a release of several inputs), `rules` the rest."""
    from dlo_data.store.arrow_table import actions_of, scalar_view, states_of

    try:
        states = states_of(table, rules.n_segments)
    except Exception as exc:
        yield Violation("state_shape", f"state column is not (70, 3) float32 per row ({exc})", rel)
        return
    eid = scalar_view(table.column("episode_id"))
    step = scalar_view(table.column("step"))
    ts = scalar_view(table.column("timestamp"))
    act, idx, dl = actions_of(table)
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
        own = rules_of.get(e, rules) if rules_of else rules
        for p in check_actions(act[a : b - 1], idx[a : b - 1], dl[a : b - 1], own):
            yield Violation(p.rule, p.message, rel, e, p.step)
        for p in check_physics(states[a:b], own):
            yield Violation(p.rule, p.message, rel, e, p.step)
        for p in check_timestamps(ts[a:b]):
            yield Violation(p.rule, p.message, rel, e, p.step)
        if acc is not None:
            acc.add_arrays(states[a:b], act[a : b - 1], idx[a : b - 1], dl[a : b - 1])


def _check_index(root: Path, m: Manifest) -> Iterator[Violation]:
    """The episode index and shard entries agree with what the shards actually hold.

    For every shard: the same episode ids as the index lists for it (none dropped, none added),
    each at the first row and with the row count the index names, with the index's source, rope
    and recipe; and the shard entry's episode and transition counts equal to the shard's.
    """
    import pyarrow.parquet as pq

    ids = m.episodes.id
    if len(set(ids)) != len(ids):
        dup = sorted({e for e in ids if ids.count(e) > 1})[:5]
        yield Violation("duplicate_episode", f"episode ids listed twice: {dup}", MANIFEST)
    idx = m.episodes
    by_shard: dict[int, list[int]] = {}
    for i, sid in enumerate(idx.shard):
        by_shard.setdefault(sid, []).append(i)
    for sid in sorted(set(by_shard) - {s.id for s in m.shards}):
        yield Violation("episode_index", f"index lists episodes in shard {sid}, which the "
                        "manifest does not name", MANIFEST, idx.id[by_shard[sid][0]])
    for s in m.shards:
        p = root / s.parquet.path
        if not p.exists():
            continue
        try:
            t = pq.read_table(p, columns=[*_LABELS, "episode_id"])
            col = t.column("episode_id").to_numpy()
            labels = {k: t.column(k) for k in _LABELS}
        except Exception:
            continue  # reported by the shard rule
        starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]]) if len(col) else np.zeros(0,
                                                                                         int)
        ends = np.r_[starts[1:], len(col)]
        held = {int(col[a]): (int(a), int(b)) for a, b in zip(starts, ends)}
        rows = by_shard.get(s.id, [])
        listed = {idx.id[i] for i in rows}
        if s.episodes != len(held):
            yield Violation("shard_totals", f"shard entry says {s.episodes} episodes, the shard "
                            f"holds {len(held)}", s.parquet.path)
        if s.transitions != len(col) - len(held):
            yield Violation("shard_totals", f"shard entry says {s.transitions} transitions, the "
                            f"shard holds {len(col) - len(held)}", s.parquet.path)
        for e in sorted(set(held) - listed)[:20]:
            yield Violation("episode_index", "episode is in the shard but missing from the "
                            "manifest's episode index (readers would skip it)", s.parquet.path, e)
        for i in rows:
            e, r, n = idx.id[i], idx.row[i], idx.rows[i]
            if e not in held:
                yield Violation("episode_index", f"index places this episode at rows {r}..{r + n} "
                                "of the shard, which does not hold it", s.parquet.path, e)
                continue
            a, b = held[e]
            if (r, n) != (a, b - a):
                yield Violation("episode_index", f"index says rows {r}..{r + n} ({n} rows), the "
                                f"shard holds this episode at rows {a}..{b} ({b - a} rows)",
                                s.parquet.path, e)
                continue
            for k in _LABELS:
                want = getattr(idx, k)[i] if i < len(getattr(idx, k)) else None
                got = labels[k][a].as_py()
                if want != got:
                    yield Violation("episode_index", f"index says {k} {want!r}, the shard's rows "
                                    f"say {got!r}", s.parquet.path, e)


_LABELS = ("source", "rope_id", "recipe_id")


def _check_totals(root: Path, m: Manifest) -> Iterator[Violation]:
    """The manifest's `totals` block equals the sums of its shard entries and index."""
    import json

    doc = json.loads((root / MANIFEST).read_bytes())
    want = {"episodes": m.n_episodes, "transitions": m.n_transitions, "rows": m.n_rows,
            "shards": len(m.shards)}
    for k, v in (doc.get("totals") or {}).items():
        if k in want and v != want[k]:
            yield Violation("manifest_totals", f"totals.{k} is {v}, the shard entries add up "
                            f"to {want[k]}", MANIFEST)


def _check_stats(m: Manifest, acc: StatsAccumulator) -> Iterator[Violation]:
    """The manifest's `stats` equal the statistics of the shards' content (recomputed here)."""
    if not m.stats:
        return  # older datasets may have none
    try:
        StatsAccumulator.from_dict(m.stats)
    except Exception as exc:
        yield Violation("manifest_stats", f"stats block is unreadable ({exc!r})", MANIFEST)
        return
    for where, a, b in _diff(m.stats, acc.to_dict(), "stats"):
        yield Violation("manifest_stats", f"{where} is {a}, the shards give {b}", MANIFEST)
        return  # one line is enough: the block is stale or edited


def _diff(a: Any, b: Any, where: str) -> Iterator[tuple[str, Any, Any]]:
    """Paths where two stats documents differ beyond float round-off (order of merging)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=lambda k: (str(k).startswith("_"), str(k))):
            if k in ("std", "quantiles"):
                continue  # derived from the moments and histograms compared here
            if k == "_hist" and isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
                yield from _diff_hist(a[k], b[k], f"{where}.{k}")
                continue
            yield from _diff(a.get(k), b.get(k), f"{where}.{k}")
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        try:
            x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        except (TypeError, ValueError):
            if a != b:
                yield where, _short(a), _short(b)
            return
        if not np.allclose(x, y, rtol=1e-6, atol=1e-9, equal_nan=True):
            yield where, _short(a), _short(b)
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if not np.isclose(a, b, rtol=1e-6, atol=1e-9):
            yield where, a, b
    elif a != b:
        yield where, _short(a), _short(b)


def _diff_hist(a: dict, b: dict, where: str) -> Iterator[tuple[str, Any, Any]]:
    """Histogram counts equal but for values that moved one bin (float64 at write time,
    float32 as stored)."""
    from dlo_data.store.statistics import _decode_hist

    x, y = _decode_hist(a), _decode_hist(b)
    if x.shape != y.shape or np.abs(x - y).sum() > max(2, 1e-4 * max(int(y.sum()), 1)):
        yield where, f"{int(x.sum())} counts", f"{int(y.sum())} counts that differ"


def _short(v: Any) -> str:
    text = json_text(v)
    return text if len(text) <= 60 else text[:57] + "..."


def json_text(v: Any) -> str:
    import json

    return json.dumps(v, default=str)


def _check_mcap(root: Path, s: ShardEntry, n_seg: int) -> Iterator[Violation]:
    """MCAP readable (CRCs) and holding exactly the Parquet states: the point clouds of a
    chunk at a time against the Parquet rows they name (one array comparison per chunk)."""
    import pyarrow.parquet as pq

    from dlo_data.store.arrow_table import scalar_view, states_of
    from dlo_data.store.mcap_shard import iter_mcap_state_batches

    if s.mcap is None or not (root / s.mcap.path).exists():
        return
    try:
        t = pq.read_table(root / s.parquet.path, columns=["episode_id", "step", "state"])
        states = states_of(t, n_seg)
        eid = scalar_view(t.column("episode_id")).astype(np.int64)
        step = scalar_view(t.column("step")).astype(np.int64)
    except Exception:
        return  # reported by the Parquet rule
    # row of (episode, step): a sorted key table, looked up a chunk at a time
    order = np.lexsort((step, eid))
    keys_e, keys_s = eid[order], step[order]
    seen = 0
    try:
        for e, st, pts in iter_mcap_state_batches(root / s.mcap.path):
            lo = np.searchsorted(keys_e, e, side="left")  # the episode's run of keys
            hi = np.searchsorted(keys_e, e, side="right")
            pos = lo + st  # where the step is when the episode's steps are 0, 1, 2, ...
            found = (st >= 0) & (pos < hi)
            found[found] = keys_s[pos[found]] == st[found]
            for i in np.flatnonzero(~found & (lo < hi)):  # other step layouts: search
                k = int(lo[i]) + int(np.searchsorted(keys_s[lo[i]:hi[i]], st[i]))
                if k < hi[i] and keys_s[k] == st[i]:
                    pos[i], found[i] = k, True
            for i in np.flatnonzero(~found):
                yield Violation("mcap_agreement", "state not in the Parquet shard", s.mcap.path,
                                int(e[i]), int(st[i]))
            rows = order[pos[found]]
            seen += len(rows)
            got = pts[found]
            if got.dtype == object or got.shape[1:] != states.shape[1:]:
                same = np.array([p.shape == states[r].shape and np.array_equal(p, states[r])
                                 for p, r in zip(got, rows)], bool)
            else:
                same = (got == states[rows]).reshape(len(rows), -1).all(axis=1)
            for i in np.flatnonzero(~same):
                yield Violation("mcap_agreement", "state differs from the Parquet shard",
                                s.mcap.path, int(eid[rows[i]]), int(step[rows[i]]))
    except DloDataError as exc:
        yield Violation("mcap_readable", exc.reason, s.mcap.path)
        return
    if seen != len(eid):
        yield Violation("mcap_agreement", f"{seen} states in MCAP, {len(eid)} in Parquet",
                        s.mcap.path)


def _rules_per_episode(m: Manifest) -> dict[int, ActionRules]:
    """A release of several inputs: each episode's own input's rules (the manifest's `rules` is
    their hull, loose enough for all), from `source.release.origin` and its provenance."""
    from dlo_data.store.provenance import ReleaseSource

    p = m.provenance
    if not isinstance(p, ReleaseSource) or p.release is None:
        return {}
    by_name = {i.get("name"): i.get("rules") for i in p.release.inputs if isinstance(i, dict)}
    names = p.release.origin.get("input") or []
    if len(names) != len(m.episodes.id) or not all(isinstance(by_name.get(n), dict)
                                                   for n in set(names)):
        return {}
    parsed = {n: ActionRules.from_dict(by_name[n]) for n in set(names)}
    return {int(e): parsed[n] for e, n in zip(m.episodes.id, names)}


def _shard_checks(root: Path, s: ShardEntry, rules: ActionRules,
                  rules_of: dict[int, ActionRules], check_mcap: bool
                  ) -> tuple[list[Violation], StatsAccumulator]:
    """Everything `validate` checks inside one shard: its files' sha256, its Parquet rows, its
    MCAP twin; with the statistics of its rows. One unit of work for `--jobs`."""
    from dlo_data.store.atomic import sha256_file

    v: list[Violation] = []
    acc = StatsAccumulator()
    for entry in (s.parquet, s.mcap):
        p = root / entry.path if entry is not None else None
        if p is not None and p.exists() and p.stat().st_size == entry.bytes \
                and sha256_file(p) != entry.sha256:
            v.append(Violation("file_sha256", "sha256 differs from the manifest (corrupted)",
                               entry.path))
    if (root / s.parquet.path).exists():
        v += _check_parquet_shard(root, s, rules, acc, rules_of)
    if check_mcap:
        v += _check_mcap(root, s, rules.n_segments)
    return v, acc


def validate_dataset(path: str | Path, *, check_mcap: bool = True, jobs: int = 1) -> Report:
    """Every rule on a dataset folder. `jobs` > 1 checks shards in that many processes (the
    report is the same, in the same order); the manifest-level checks run once."""
    root = Path(path)
    report = Report(str(root))
    try:
        m = load_manifest(root)  # structure checked first (schemas/manifest-v1.json)
    except DloDataError as exc:
        report.violations.append(Violation("manifest", exc.reason, exc.file or str(root)))
        return report
    rules = ActionRules.from_dict(m.rules)
    v = report.violations
    acc = StatsAccumulator()
    v += file_violations(root, m, hash_files=False)  # missing, extra, sizes; sha256 per shard
    rules_of = _rules_per_episode(m)
    args = [(root, s, rules, rules_of, check_mcap) for s in m.shards]
    if jobs > 1 and len(args) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(jobs, len(args))) as pool:
            results = list(pool.map(_shard_checks, *zip(*args)))
    else:
        results = [_shard_checks(*a) for a in args]
    for shard_violations, shard_acc in results:  # shard order, whatever finished first
        v += shard_violations
        acc.merge(shard_acc)
    v += _check_index(root, m)
    v += _check_totals(root, m)
    if not report.errors:  # stats of damaged shards would only repeat what is reported
        v += _check_stats(m, acc)
    report.checked = {"shards": len(m.shards), "episodes": m.n_episodes,
                      "transitions": m.n_transitions}
    return report
