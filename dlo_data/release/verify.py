"""`dlo-data verify REL`: is this release exactly what its card and manifest say it is?

Checks, in order: every file against `checksums.sha256`; the manifest and every dataset rule
(`dlo-data validate`); the release block (splits disjoint, covering the episode index, their
files, rows, bytes and episode ids as on disk); the card's YAML metadata against the metadata
re-derived from the files. Any error makes the command exit non-zero.
"""

from __future__ import annotations

import fnmatch
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dlo_data.errors import DloDataError
from dlo_data.release import layout as L
from dlo_data.release.checksums import checksum_problems, read_checksums
from dlo_data.store.arrow_table import ACTION_COLUMNS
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


def _split_files(root: Path, rel: dict[str, Any], m: Manifest, report: VerifyReport) -> None:
    """Each split's files against its manifest entry, and each config's episodes against that
    config's own action bounds (the manifest holds the union), reading every file once."""
    import pyarrow as pa

    from dlo_data.records import ActionRules
    from dlo_data.store.parquet_shard import open_checked_shard, read_row_groups

    def err(message: str) -> None:
        report.error("release_files", message)
    crc = {s.parquet.path: s.footer_crc32 for s in m.shards}
    seen: dict[int, str] = {}
    by_episode = _rules_by_episode(rel, m)
    on_disk = {p.relative_to(root).as_posix() for p in (root / "data").rglob("*.parquet")}
    listed: set[str] = set()
    for config, by_split in rel["splits"].items():
        rules_dict = (rel.get("rules") or {}).get(config)
        rules = ActionRules.from_dict(rules_dict) if rules_dict else None
        for split, d in by_split.items():
            where = f"{config}/{split}"
            pattern = L.data_files_glob(config, split)
            matched = {f for f in on_disk if fnmatch.fnmatchcase(f, pattern)}
            if matched != set(d["files"]):
                err(f"{where}: files matching {pattern} are {sorted(matched)}, the manifest lists "
                    f"{sorted(d['files'])}")
            listed |= set(d["files"])
            rows, nbytes, ids = 0, 0, set()
            for f in d["files"]:
                p = root / f
                if not p.exists():
                    continue  # reported by the checksum and file rules
                try:  # the store's checked open and row-group reads: footer, version, CRC-32s
                    pf = open_checked_shard(p, footer_crc32=crc.get(f), name=f)
                    cols = ["episode_id", "source", *ACTION_COLUMNS]
                    groups = read_row_groups(p, cols, footer_crc32=crc.get(f))
                    t = pa.concat_tables(groups) if groups else pf.schema_arrow.empty_table()
                except Exception as exc:
                    err(f"{f}: unreadable Parquet ({exc})")
                    continue
                rows += pf.metadata.num_rows
                nbytes += p.stat().st_size
                ids |= set(t.column("episode_id").to_pylist())
                sources = set(t.column("source").to_pylist())
                if sources != {config}:
                    err(f"{f}: holds source {sorted(sources)}, expected only {config!r}")
                if rules is not None:  # episodes without input rules (older releases)
                    _config_rules(f, t, config, rules, report, skip=by_episode)
                _input_rules(f, p, t, by_episode, report)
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


def _rules_by_episode(rel: dict[str, Any], m: Manifest) -> dict[int, tuple[str, Any]]:
    """Release episode id -> (input name, that input's own rules), from the release block."""
    from dlo_data.records import ActionRules

    rules = {i["name"]: ActionRules.from_dict(i["rules"])
             for i in rel.get("provenance", {}).get("inputs", []) if i.get("rules")}
    names = (rel.get("origin") or {}).get("input") or []
    return {e: (n, rules[n]) for e, n in zip(m.episodes.id, names) if n in rules}


def _input_rules(f: str, path: Path, t: Any, by_episode: dict[int, tuple[str, Any]],
                 report: VerifyReport) -> None:
    """Every episode of one file against the rules of the input it came from (rope geometry
    and action law), since the manifest's `rules` are only the hull of all inputs."""
    import numpy as np
    import pyarrow.parquet as pq

    from dlo_data.checks import check_actions, check_physics
    from dlo_data.store.arrow_table import actions_of, scalar_view, states_of

    eid = scalar_view(t.column("episode_id"))
    if not any(int(e) in by_episode for e in np.unique(eid)):
        return
    n_seg = next(iter(by_episode.values()))[1].n_segments
    states = states_of(pq.read_table(path, columns=["state"]), n_seg)
    act, idx, dl = actions_of(t)
    starts = np.flatnonzero(np.r_[True, eid[1:] != eid[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(eid)]):
        found = by_episode.get(int(eid[a]))
        if found is None:
            continue
        name, rules = found
        problems = [*check_actions(act[a : b - 1], idx[a : b - 1], dl[a : b - 1], rules),
                    *check_physics(states[a:b], rules)]
        for p in problems:
            report.error(p.rule, f"{f}, episode {int(eid[a])}, step {p.step}: [{p.rule}] "
                                 f"{p.message} (rules of input {name!r})")


def _config_rules(f: str, t: Any, config: str, rules: Any, report: VerifyReport,
                  skip: dict[int, Any] | None = None) -> None:
    """One file's episodes against its config's action rules."""
    import numpy as np

    from dlo_data.checks import check_actions
    from dlo_data.store.arrow_table import actions_of, scalar_view

    eid = scalar_view(t.column("episode_id"))
    act, idx, dl = actions_of(t)
    starts = np.flatnonzero(np.r_[True, eid[1:] != eid[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(eid)]):
        if skip and int(eid[a]) in skip:
            continue
        for p in check_actions(act[a : b - 1], idx[a : b - 1], dl[a : b - 1], rules):
            report.error(p.rule, f"{f}, episode {int(eid[a])}, step {p.step}: "
                                 f"[{p.rule}] {p.message} ({config} rules)")


def _card(root: Path, m: Manifest, report: VerifyReport) -> None:
    from dlo_data.release.card import card_metadata, parse_card, render_card

    path = root / L.CARD
    if not path.exists():
        report.error("card", f"{L.CARD}: missing (the dataset card)")
        return
    text = path.read_text()
    try:
        got = parse_card(text, file=str(path))
    except DloDataError as exc:
        report.error("card", str(exc))
        return
    want = card_metadata(root, m)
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
    if text != render_card(root):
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


def verify_release(path: str | Path, *, check_mcap: bool = True) -> VerifyReport:
    from dlo_data.release.block import release_block
    from dlo_data.validate import validate_dataset

    root = Path(path)
    report = VerifyReport(str(root))
    if not root.is_dir():
        report.error("release_folder", f"{root}: no such release folder")
        return report
    try:
        for problem in checksum_problems(root):
            report.error("checksums", problem)
        report.checked["files"] = len(read_checksums(root))
    except DloDataError as exc:
        report.error("checksums", str(exc))
    try:
        m = load_manifest(root)
        rel = release_block(m, file=str(root / "manifest.json"))
    except DloDataError as exc:
        report.error("manifest", str(exc))
        return report
    v = validate_dataset(root, check_mcap=check_mcap)
    for x in v.violations:  # .cache/ (an interrupted push's state) is allowed by integrity
        if x.severity == "error":
            report.error(x.rule, str(x))
        else:
            report.warnings.append(str(x))
    _split_files(root, rel, m, report)
    _card(root, m, report)
    report.checked.update({"episodes": m.n_episodes,
                           "transitions": m.n_transitions, "configs": list(rel["splits"])})
    return report
