"""Every check `dlo-data validate` runs, each a small named rule.

Rules never raise on bad data: they collect `Violation`s naming the file, episode and step, so a
user sees every problem in one run. Exit status is 0 only when the list is empty.

Shards are independent units of work (`jobs` processes check them, `dlo_data.jobs`): each
unit hashes its files, checks its Parquet rows (`dlo_data.shard_checks`, every rule on every
episode) and its MCAP twin, and brings back its statistics and the facts the manifest-level
checks need (episode runs, labels), so no shard is read twice. `dlo-data verify` runs this same
code on a release and uses those facts for its split checks.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dlo_data.errors import DloDataError, SchemaVersionError
from dlo_data.records import ActionRules
from dlo_data.schema import current_schema
from dlo_data.shard_checks import RulesOf
from dlo_data.stats import StatsAccumulator
from dlo_data.store.integrity import Violation, file_violations
from dlo_data.store.layout import MANIFEST
from dlo_data.store.manifest import Manifest, ShardEntry, load_manifest
from dlo_data.store.shard_reader import ShardOpenError, ShardReader

_LABELS = ("source", "rope_id", "recipe_id")


@dataclass
class ShardFacts:
    """What one shard's rows hold, gathered while its rows are checked, so the manifest-level
    checks (`_check_index`) and `verify`'s split checks need not read the shard again."""

    rows: int  # rows in the file (footer)
    ids: np.ndarray  # episode id of each run of equal ids, in row order
    starts: np.ndarray  # first row of each run
    ends: np.ndarray  # one past its last row
    labels: dict[str, list[Any]]  # source, rope_id, recipe_id at each run's first row
    sources: list[str]  # every distinct `source` value of the rows, sorted


@dataclass
class Report:
    path: str
    violations: list[Violation] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=dict)
    # not in to_dict: for `verify`, which runs validate and checks the same shards further
    facts: dict[str, ShardFacts] = field(default_factory=dict, repr=False)  # Parquet path ->
    sha256: dict[str, str] = field(default_factory=dict, repr=False)  # shard file -> digest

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


def _facts(table: pa.Table, rows: int) -> ShardFacts | None:
    import pyarrow.compute as pc

    from dlo_data.shard_checks import episode_runs
    from dlo_data.store.arrow_table import scalar_view

    try:
        eid = scalar_view(table.column("episode_id"))
        starts, ends = episode_runs(eid)
        at = pa.array(starts, type=pa.int64())
        labels = {k: table.column(k).take(at).to_pylist() for k in _LABELS}
        sources = sorted(str(x) for x in pc.unique(table.column("source")).to_pylist())
    except Exception:  # a column missing or mistyped: reported by the column rules
        return None
    return ShardFacts(rows, eid[starts], starts, ends, labels, sources)


def _check_parquet_shard(root: Path, s: ShardEntry, rules: ActionRules,
                         acc: StatsAccumulator, rules_of: RulesOf | None = None
                         ) -> tuple[list[Violation], ShardFacts | None]:
    rel = s.parquet.path
    try:  # opened without the footer CRC-32 first: an unreadable footer is named as such
        pf = ShardReader(root / rel, name=rel)
    except SchemaVersionError as exc:
        return [Violation("schema_version", exc.reason, rel)], None
    except ShardOpenError as exc:
        return [Violation(exc.rule, exc.reason, rel)], None
    with pf:
        return _check_opened_shard(pf, s, rules, acc, rules_of)


def _check_opened_shard(pf: ShardReader, s: ShardEntry, rules: ActionRules,
                        acc: StatsAccumulator, rules_of: RulesOf | None
                        ) -> tuple[list[Violation], ShardFacts | None]:
    """The column, row-count and row rules on a shard `_check_parquet_shard` opened."""
    from dlo_data.shard_checks import check_rows

    rel = s.parquet.path
    v: list[Violation] = []
    schema = current_schema()
    for f in schema.fields:
        if f.name not in pf.schema_arrow.names:
            if f.nullable:
                continue  # older minor versions may lack optional columns
            v.append(Violation("column_missing", f"column {f.name!r} is missing", rel))
            continue
        got = pf.schema_arrow.field(f.name).type
        if got != f.arrow_type:
            v.append(Violation("column_type", f"column {f.name!r} is {got}, expected "
                               f"{f.arrow_type}", rel))
    if pf.metadata.num_rows != s.rows:
        v.append(Violation("row_count", f"{pf.metadata.num_rows} rows, manifest says {s.rows}",
                           rel))
    try:  # the footer's CRC-32, then each row group's before decoding: damage is named, not read
        pf.check_footer(s.footer_crc32)
        groups = pf.read_groups()
        table = pa.concat_tables(groups) if groups else pf.schema_arrow.empty_table()
    except DloDataError as exc:
        return [*v, Violation("parquet_data", exc.reason, rel)], None
    except Exception as exc:
        return [*v, Violation("parquet_data", f"cannot decode data pages ({exc})", rel)], None
    v += check_rows(table, rel, rules, acc, rules_of)
    return v, _facts(table, pf.metadata.num_rows)


def _labels_from_file(path: Path) -> ShardFacts | None:
    """The facts `_check_index` needs, read from the file (a shard whose rows could not be
    checked: its labels may still be readable, and an index edit is still worth naming).

    Read past the store's checks on purpose: the shard is already reported as damaged, and
    these labels are only compared with the index, never returned as data."""
    import pyarrow.parquet as pq

    try:
        t = pq.read_table(path, columns=[*_LABELS, "episode_id"])
    except Exception:
        return None  # reported by the shard rule
    return _facts(t, t.num_rows)


def _check_index(root: Path, m: Manifest, facts: Mapping[str, ShardFacts] | None = None
                 ) -> Iterator[Violation]:
    """The episode index and shard entries agree with what the shards actually hold.

    For every shard: the same episode ids as the index lists for it (none dropped, none added),
    each at the first row and with the row count the index names, with the index's source, rope
    and recipe; and the shard entry's episode and transition counts equal to the shard's.
    `facts` (from the shard checks) saves reading the shards again.
    """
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
        f = (facts or {}).get(s.parquet.path) or _labels_from_file(p)
        if f is None:
            continue
        n_rows = int(f.ends[-1]) if len(f.ends) else 0
        held = {int(e): (int(a), int(b), k)
                for k, (e, a, b) in enumerate(zip(f.ids, f.starts, f.ends))}
        rows = by_shard.get(s.id, [])
        listed = {idx.id[i] for i in rows}
        if s.episodes != len(held):
            yield Violation("shard_totals", f"shard entry says {s.episodes} episodes, the shard "
                            f"holds {len(held)}", s.parquet.path)
        if s.transitions != n_rows - len(held):
            yield Violation("shard_totals", f"shard entry says {s.transitions} transitions, the "
                            f"shard holds {n_rows - len(held)}", s.parquet.path)
        for e in sorted(set(held) - listed)[:20]:
            yield Violation("episode_index", "episode is in the shard but missing from the "
                            "manifest's episode index (readers would skip it)", s.parquet.path, e)
        for i in rows:
            e, r, n = idx.id[i], idx.row[i], idx.rows[i]
            if e not in held:
                yield Violation("episode_index", f"index places this episode at rows {r}..{r + n} "
                                "of the shard, which does not hold it", s.parquet.path, e)
                continue
            a, b, k = held[e]
            if (r, n) != (a, b - a):
                yield Violation("episode_index", f"index says rows {r}..{r + n} ({n} rows), the "
                                f"shard holds this episode at rows {a}..{b} ({b - a} rows)",
                                s.parquet.path, e)
                continue
            for lab in _LABELS:
                want = getattr(idx, lab)[i] if i < len(getattr(idx, lab)) else None
                got = f.labels[lab][k]
                if want != got:
                    yield Violation("episode_index", f"index says {lab} {want!r}, the shard's "
                                    f"rows say {got!r}", s.parquet.path, e)


def _unchecked_shards(root: Path, m: Manifest) -> Iterator[Violation]:
    """One warning for shards written before read checksums (issue 33): validate checks their
    sha256 now, but readers cannot check them at every read; `dlo-data upgrade` adds them."""
    old = [s for s in m.shards if s.footer_crc32 is None]
    if old:
        yield Violation("no_read_checksums", f"{len(old)} of {len(m.shards)} shard(s) carry no "
                        "read checksums (written before them): readers cannot detect a "
                        f"corrupted byte in them; `dlo-data upgrade {root}` rewrites them with "
                        "checksums", old[0].parquet.path, severity="warning")


def _check_totals(root: Path, m: Manifest) -> Iterator[Violation]:
    """The manifest's `totals` block equals the sums of its shard entries and index."""
    from dlo_data.store.manifest import read_manifest_doc

    # the block as read from disk with the manifest (one built in memory: read it now)
    recorded = m.recorded_totals if m.file is not None else (
        read_manifest_doc(root).get("totals") or {})
    want = {"episodes": m.n_episodes, "transitions": m.n_transitions, "rows": m.n_rows,
            "shards": len(m.shards)}
    for k, v in recorded.items():
        if k in want and v != want[k]:
            yield Violation("manifest_totals", f"totals.{k} is {v}, the shard entries add up "
                            f"to {want[k]}", MANIFEST)


def _check_stats(m: Manifest, acc: StatsAccumulator) -> Iterator[Violation]:
    """The manifest's `stats` equal the statistics of the shards' content (recomputed here).

    An empty or missing block on a dataset with episodes is refused too: readers would
    normalise with nothing (`"stats": {}` passed before issue 33); a malformed one is named."""
    from dlo_data.errors import DatasetCorruptError

    if not m.stats:
        if m.n_episodes:
            yield Violation("manifest_stats", f"stats block is empty for {m.n_episodes} "
                            "episodes (a resumed writer rebuilds it from the shards)", MANIFEST)
        return
    try:
        StatsAccumulator.parse(m.stats)
    except DatasetCorruptError as exc:
        yield Violation("manifest_stats", exc.reason, MANIFEST)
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
    chunk at a time against the Parquet rows they name (one array comparison per chunk); and
    the diagnostic and quality columns of its `/rope/columns` (protobuf twins written since
    that topic) equal to the Parquet rows' (`store/mcap_columns.py`)."""
    from dlo_data.store.arrow_table import scalar_view, states_of
    from dlo_data.store.mcap_columns import Gathered, carried, column_disagreements
    from dlo_data.store.mcap_shard import iter_mcap_state_batches

    if s.mcap is None or not (root / s.mcap.path).exists():
        return
    try:  # the Parquet side read checked, as every read of a shard is
        with ShardReader(root / s.parquet.path, footer_crc32=s.footer_crc32) as pf:
            cols = ["episode_id", "step", "state",
                    *(f.name for f in carried() if f.name in pf.schema_arrow.names)]
            groups = pf.read_groups(cols)
            t = pa.concat_tables(groups) if groups else pf.schema_arrow.empty_table().select(cols)
        states = states_of(t, n_seg)
        eid = scalar_view(t.column("episode_id")).astype(np.int64)
        step = scalar_view(t.column("step")).astype(np.int64)
    except Exception:
        return  # reported by the Parquet rule
    # row of (episode, step): a sorted key table, looked up a chunk at a time
    order = np.lexsort((step, eid))
    keys_e, keys_s = eid[order], step[order]
    seen = 0
    gathered = Gathered()  # /rope/columns, read on the same pass over the chunks
    try:
        for e, st, pts in iter_mcap_state_batches(root / s.mcap.path, gathered):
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
        return
    try:
        for why, e, st in column_disagreements(root / s.mcap.path, t, gathered=gathered):
            yield Violation("mcap_agreement", why, s.mcap.path, e, st)
    except DloDataError as exc:
        yield Violation("mcap_readable", exc.reason, s.mcap.path)


def rules_per_episode(m: Manifest) -> dict[int, tuple[ActionRules, str]]:
    """A release: the rules each episode is held to, beyond the manifest's `rules` (the hull
    of all inputs, loose enough for every one): its own input's rules (recorded in
    `source.release.provenance.inputs[].rules`, found by `origin.input`), else, for a release
    without that record, its config's rules (`source.release.rules[source]`). Each comes with
    the label its violations carry. Empty for a plain dataset."""
    from dlo_data.store.provenance import ReleaseSource

    p = m.provenance
    if not isinstance(p, ReleaseSource) or p.release is None:
        return {}
    by_input = {i.get("name"): ActionRules.from_dict(i["rules"]) for i in p.release.inputs
                if isinstance(i, dict) and isinstance(i.get("rules"), dict)}
    by_config = {c: ActionRules.from_dict(r) for c, r in (p.release.rules or {}).items()
                 if isinstance(r, dict)}
    names = p.release.origin.get("input") or []
    if len(names) != len(m.episodes.id):
        names = []
    out: dict[int, tuple[ActionRules, str]] = {}
    own_input = {n: (r, f"rules of input {n!r}") for n, r in by_input.items()}
    own_config = {c: (r, f"{c} rules") for c, r in by_config.items()}
    for pos, e in enumerate(m.episodes.id):
        name = names[pos] if names else None
        if name in own_input:
            out[int(e)] = own_input[name]
        elif pos < len(m.episodes.source) and m.episodes.source[pos] in own_config:
            out[int(e)] = own_config[m.episodes.source[pos]]
    return out


@dataclass
class ShardResult:
    """One shard's checks, as a worker hands them back."""

    violations: list[Violation]
    stats: StatsAccumulator
    facts: ShardFacts | None
    sha256: dict[str, str]  # file -> digest, for the files that were hashed or given


def _shard_checks(root: Path, s: ShardEntry, rules: ActionRules, rules_of: RulesOf,
                  check_mcap: bool, known: Mapping[str, str] | None = None) -> ShardResult:
    """Everything `validate` checks inside one shard: its files' sha256, its Parquet rows, its
    MCAP twin; with the statistics of its rows. One unit of work for `--jobs`. `known` holds
    digests the caller has just computed of these very files (verify hashes every file of a
    release once): they are compared instead of hashing the file a second time."""
    from dlo_data.store.atomic import sha256_file

    v: list[Violation] = []
    acc = StatsAccumulator()
    digests: dict[str, str] = {}
    for entry in (s.parquet, s.mcap):
        p = root / entry.path if entry is not None else None
        if p is not None and entry is not None and p.exists() and p.stat().st_size == entry.bytes:
            got = (known or {}).get(entry.path) or sha256_file(p)
            digests[entry.path] = got
            if got != entry.sha256:
                v.append(Violation("file_sha256", "sha256 differs from the manifest (corrupted)",
                                   entry.path))
    facts = None
    if (root / s.parquet.path).exists():
        shard_v, facts = _check_parquet_shard(root, s, rules, acc, rules_of)
        v += shard_v
    if check_mcap:
        v += _check_mcap(root, s, rules.n_segments)
    return ShardResult(v, acc, facts, digests)


def validate_dataset(path: str | Path, *, check_mcap: bool = True, jobs: int = 1,
                     known_sha256: Mapping[str, str] | None = None,
                     manifest: Manifest | None = None) -> Report:
    """Every rule on a dataset folder. `jobs` > 1 checks shards in that many processes (the
    report is the same, in the same order); the manifest-level checks run once.
    `known_sha256` (file -> digest just computed by the caller) spares hashing those again;
    `manifest`, the folder's manifest the caller has just loaded, loading it again."""
    from dlo_data.jobs import ordered_map

    root = Path(path)
    report = Report(str(root))
    try:  # structure checked first (schemas/manifest-v1.json)
        m = manifest if manifest is not None else load_manifest(root)
    except DloDataError as exc:
        report.violations.append(Violation("manifest", exc.reason, exc.file or str(root)))
        return report
    rules = ActionRules.from_dict(m.rules)
    v = report.violations
    acc = StatsAccumulator()
    v += file_violations(root, m, hash_files=False)  # missing, extra, sizes; sha256 per shard
    rules_of = rules_per_episode(m)
    known = dict(known_sha256 or {})
    own: dict[int, dict[int, tuple[ActionRules, str]]] = {}  # shard id -> its episodes' rules
    for e, sid in zip(m.episodes.id, m.episodes.shard):
        if int(e) in rules_of:
            own.setdefault(sid, {})[int(e)] = rules_of[int(e)]
    calls = [(root, s, rules, own.get(s.id, {}), check_mcap,
              {k: known[k] for k in _files_of(s) if k in known}) for s in m.shards]
    results = ordered_map(_shard_checks, calls, jobs)
    for r in results:  # shard order, whatever finished first
        v += r.violations
        acc.merge(r.stats)
        report.sha256.update(r.sha256)
    report.facts = {s.parquet.path: r.facts for s, r in zip(m.shards, results)
                    if r.facts is not None}
    v += _check_index(root, m, report.facts)
    v += _check_totals(root, m)
    v += _unchecked_shards(root, m)
    if not report.errors:  # stats of damaged shards would only repeat what is reported
        v += _check_stats(m, acc)
    report.checked = {"shards": len(m.shards), "episodes": m.n_episodes,
                      "transitions": m.n_transitions}
    return report


def _files_of(s: ShardEntry) -> list[str]:
    return [e.path for e in (s.parquet, s.mcap) if e is not None]
