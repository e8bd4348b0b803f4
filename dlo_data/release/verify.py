"""`dlo-data verify REL`: is this release exactly what its card and manifest say it is?

Checks, in order: every file against `checksums.sha256`; the manifest and every dataset rule
(`dlo-data validate`'s own code, which holds each episode to the rules of the input it came
from); the release block (splits disjoint, covering the episode index, their files, rows,
bytes, sources and episode ids as on disk); the card's YAML metadata against the metadata
re-derived from the files. Any error makes the command exit non-zero.

Every file is hashed once (in parallel, `jobs`): the digests serve the checksum list, the
manifest's sha256 per shard and the key of `verified` records; the shards are read once, by
validate's shard checks, whose facts (episode runs, sources, rows) the split checks reuse.
When this installation already verified these exact bytes in full (`dlo_data.release.verified`
says when that is sound), the deep checks are not run again unless `full` is asked for.
"""

from __future__ import annotations

import fnmatch
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dlo_data.errors import DloDataError
from dlo_data.release import layout as L
from dlo_data.release.checksums import checksum_problems, read_checksums
from dlo_data.store.manifest import Manifest, load_manifest


@dataclass
class VerifyReport:
    path: str
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    checked: dict[str, Any] = field(default_factory=dict)
    error_rules: list[str] = field(default_factory=list)  # the rule of each error, in order

    @property
    def ok(self) -> bool:
        return not self.errors

    def error(self, rule: str, message: str) -> None:
        self.errors.append(message)
        self.error_rules.append(rule)

    def counts(self) -> dict[str, int]:
        """Errors per rule, most frequent first (errors added without a rule count as 'other')."""
        rules = self.error_rules + ["other"] * (len(self.errors) - len(self.error_rules))
        return dict(Counter(rules).most_common())

    def summary(self) -> str:
        """One line: how many errors, by rule."""
        parts = ", ".join(f"{r} {n}" for r, n in self.counts().items())
        return f"{len(self.errors)} error(s) ({parts})" if self.errors else "no errors"

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "ok": self.ok, "errors": self.errors,
                "error_counts": self.counts(), "warnings": self.warnings,
                "checked": self.checked}


class ReleaseCheckError(DloDataError):
    """A release just built failed `verify`; nothing was published under the output name."""

    def __init__(self, report: VerifyReport, *, file: str | None = None, examples: int = 3
                 ) -> None:
        self.report = report
        lines = [f"the release failed its own check, nothing was written: {report.summary()}"]
        lines += [f"  e.g. {e}" for e in report.errors[:examples]]
        if len(report.errors) > examples:
            lines.append(f"  ... and {len(report.errors) - examples} more "
                         "(`dlo-data validate` on each input shows all of its own)")
        super().__init__("\n".join(lines), file=file)


def _split_files(root: Path, rel: dict[str, Any], m: Manifest, report: VerifyReport,
                 facts: Mapping[str, Any] | None = None) -> None:
    """Each split's files against its manifest entry: names, rows, bytes, sources, episode
    ids; splits disjoint and covering the episode index. `facts` (validate's, per Parquet file)
    saves reading the files again; a file without facts is opened here."""
    def err(message: str) -> None:
        report.error("release_files", message)
    crc = {s.parquet.path: s.footer_crc32 for s in m.shards}
    seen: dict[int, str] = {}
    on_disk = {p.relative_to(root).as_posix() for p in (root / "data").rglob("*.parquet")}
    listed: set[str] = set()
    for config, by_split in rel["splits"].items():
        for split, d in by_split.items():
            where = f"{config}/{split}"
            pattern = L.data_files_glob(config, split)
            matched = {f for f in on_disk if fnmatch.fnmatchcase(f, pattern)}
            if matched != set(d["files"]):
                err(f"{where}: files matching {pattern} are {sorted(matched)}, the manifest lists "
                    f"{sorted(d['files'])}")
            listed |= set(d["files"])
            rows, nbytes = 0, 0
            ids: set[int] = set()
            for f in d["files"]:
                p = root / f
                if not p.exists():
                    continue  # reported by the checksum and file rules
                got = (facts or {}).get(f) or _read_facts(p, f, crc.get(f), err)
                if got is None:
                    continue
                n_rows, file_ids, sources = got
                rows += n_rows
                nbytes += p.stat().st_size
                ids |= file_ids
                if sources != [config]:
                    err(f"{f}: holds source {sources}, expected only {config!r}")
            if rows != d["rows"]:
                err(f"{where}: {rows} rows in its files, the manifest says {d['rows']}")
            if nbytes != d["parquet_bytes"]:
                err(f"{where}: {nbytes} B of Parquet, the manifest says {d['parquet_bytes']} B")
            if ids != set(d["episode_ids"]) or len(ids) != d["episodes"]:
                err(f"{where}: episode ids in the files differ from the manifest's split list "
                    f"({len(ids)} in files, {len(d['episode_ids'])} listed)")
            for e in d["episode_ids"]:
                if e in seen:
                    err(f"episode {e} is in both {seen[e]} and {where}")
                seen[e] = where
    stray = sorted(on_disk - listed)
    if stray:
        err(f"Parquet files outside every split: {stray}")
    index = set(m.episodes.id)
    if set(seen) != index:
        err(f"splits hold {len(seen)} episodes, the episode index {len(index)}")
    report.checked["episodes_in_splits"] = len(seen)


def _read_facts(p: Path, f: str, footer_crc32: int | None, err: Any
                ) -> tuple[int, set[int], list[str]] | None:
    """(rows, episode ids, sorted sources) of one Parquet file, through the store's one checked
    open (`ShardReader`: footer, version, CRC-32s); None, reported, when unreadable."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from dlo_data.store.shard_reader import ShardReader

    try:
        with ShardReader(p, footer_crc32=footer_crc32, name=f) as pf:
            groups = pf.read_groups(["episode_id", "source"])
            t = pa.concat_tables(groups) if groups else pf.schema_arrow.empty_table()
            rows = pf.num_rows
        ids = {int(x) for x in pc.unique(t.column("episode_id")).to_pylist()}
        sources = sorted(str(x) for x in pc.unique(t.column("source")).to_pylist())
    except Exception as exc:
        err(f"{f}: unreadable Parquet ({exc})")
        return None
    return rows, ids, sources


def _card(root: Path, m: Manifest, report: VerifyReport) -> None:
    from dlo_data.release.card import card_metadata, parse_card, render_card

    path = root / L.CARD
    if not path.exists():
        report.error("card", f"{L.CARD}: missing (the dataset card)")
        return
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        report.error("card", f"{L.CARD}: not UTF-8 text ({exc.reason} at byte {exc.start})")
        return
    try:
        got = parse_card(text, file=str(path))
        want = card_metadata(root, m)
        rendered = render_card(root, m)
    except DloDataError as exc:  # e.g. meta/stats.json damaged: the card cannot be checked
        report.error("card", str(exc))
        return
    for key, value in want.items():
        if got.get(key) != value:
            where, card_v, files_v = _first_difference(got.get(key), value, key)
            report.error("card", f"{L.CARD}: YAML `{where}` is {_short(card_v)} in the card but "
                                 f"{_short(files_v)} in the files")
    if "robotics" not in (got.get("task_categories") or []):
        report.error("card", f"{L.CARD}: task_categories lacks 'robotics'")
    for fig in L.FIGURES.values():
        if f"]({fig})" in text and not (root / fig).exists():
            report.error("card", f"{L.CARD}: embeds {fig}, which is missing")
    if text != rendered:
        report.warnings.append(f"{L.CARD}: prose differs from what dlo-data renders for these "
                               "files (edited by hand?)")


def _first_difference(got: Any, want: Any, where: str) -> tuple[str, Any, Any]:
    """The first field (dotted path, list indices) where two YAML values differ."""
    if isinstance(got, dict) and isinstance(want, dict):
        for k in list(want) + [k for k in got if k not in want]:
            if got.get(k) != want.get(k):
                return _first_difference(got.get(k), want.get(k), f"{where}.{k}")
    if isinstance(got, list) and isinstance(want, list) and len(got) == len(want):
        for i, (a, b) in enumerate(zip(got, want)):
            if a != b:
                return _first_difference(a, b, f"{where}[{i}]")
    return where, got, want


def _short(v: Any, n: int = 160) -> str:
    s = repr(v)
    return s if len(s) <= n else s[:n] + "..."


def _hash(root: Path, rel: str) -> str:
    from dlo_data.store.atomic import sha256_file

    return sha256_file(root / rel)


def folder_digests(root: Path, jobs: int = 1,
                   known: Mapping[str, tuple[int, str]] | None = None) -> dict[str, str]:
    """sha256 of every file of the folder (relative posix path -> digest), `.cache/` (an
    interrupted push's state, which no check reads) left out; `jobs` processes. `known`
    (path -> (size, sha256) its writer just hashed) is taken as is for files of that size."""
    from dlo_data.jobs import ordered_map
    from dlo_data.release.checksums import UPLOAD_CACHE

    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    files = [f for f in files if not f.startswith(UPLOAD_CACHE)]
    size = {f: (root / f).stat().st_size for f in files}
    out = {f: known[f][1] for f in files if known and f in known and known[f][0] == size[f]}
    files = [f for f in files if f not in out]
    big = [f for f in files if size[f] >= (1 << 20)]
    small = [f for f in files if f not in set(big)]
    out.update({f: _hash(root, f) for f in small})  # not worth a process each
    out.update(zip(big, ordered_map(_hash, [(root, f) for f in big], jobs)))
    return dict(sorted(out.items()))


def verify_release(path: str | Path, *, check_mcap: bool = True, jobs: int = 1,
                   full: bool = False,
                   known_sha256: Mapping[str, tuple[int, str]] | None = None) -> VerifyReport:
    """Every check on a release folder. `jobs` processes hash files and check shards (the
    report is the same for any number). Unless `full`, a passing full verification of these
    exact bytes by this code (`dlo_data.release.verified`) is reported instead of repeating
    the deep checks; `checked["reused"]` then says so.

    `known_sha256` (path -> (size, sha256)): digests the caller took of files it has just
    written and read back (the release builder's shard entries), not hashed again; every
    other file is. The deep checks still read every shard."""
    from dlo_data.release import verified
    from dlo_data.release.block import release_block
    from dlo_data.validate import validate_dataset

    root = Path(path)
    report = VerifyReport(str(root))
    if not root.is_dir():
        report.error("release_folder", f"{root}: no such release folder")
        return report
    # not a release (no checksum list): said below without hashing a whole dataset first
    digests = (folder_digests(root, jobs, known_sha256) if (root / L.CHECKSUMS).exists()
               else {})
    try:
        for problem in checksum_problems(root, digests):
            report.error("checksums", problem)
        report.checked["files"] = len(read_checksums(root))
    except DloDataError as exc:
        report.error("checksums", str(exc))
    key = verified.content_key(digests, check_mcap)
    if not full and report.ok:
        keys = [key] if check_mcap else [key, verified.content_key(digests, True)]
        for k in keys:  # a verification with the MCAP check covers one without
            doc = verified.lookup(k)
            if doc is not None:
                report.checked.update(doc.get("checked") or {})
                report.warnings += [str(w) for w in doc.get("warnings") or []]
                report.checked["reused"] = {
                    "verified_at": doc.get("verified_at"), "by": doc.get("tool"),
                    "check_mcap": doc.get("check_mcap"),
                    "why": "every file has the sha256 of a release this installation verified "
                           "in full; pass --full to run the deep checks again"}
                return report
    try:
        m = load_manifest(root)
        rel = release_block(m, file=str(root / "manifest.json"))
    except DloDataError as exc:
        report.error("manifest", str(exc))
        return report
    v = validate_dataset(root, check_mcap=check_mcap, jobs=jobs, known_sha256=digests,
                         manifest=m)
    for x in v.violations:  # .cache/ (an interrupted push's state) is allowed by integrity
        if x.severity == "error":
            report.error(x.rule, str(x))
        else:
            report.warnings.append(str(x))
    facts = {f: (x.rows, {int(e) for e in x.ids.tolist()}, x.sources)
             for f, x in v.facts.items()}
    _split_files(root, rel, m, report, facts)
    _card(root, m, report)
    report.checked.update({"episodes": m.n_episodes,
                           "transitions": m.n_transitions, "configs": list(rel["splits"])})
    if report.ok:
        verified.record(key, checked=report.checked, warnings=report.warnings,
                        check_mcap=check_mcap)
    return report
