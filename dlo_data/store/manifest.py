"""The dataset manifest: what is committed, where, with what checksums, under which rules.

The manifest is the commit record: a shard exists for readers only once the manifest names it.
It round-trips JSON and is always replaced atomically.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dlo_data.errors import DatasetCorruptError
from dlo_data.records import ActionRules
from dlo_data.schema import check_readable
from dlo_data.store.atomic import write_bytes_atomic
from dlo_data.store.layout import FORMAT_NAME, MANIFEST
from dlo_data.store.provenance import (
    Producer,
    ReleaseSource,
    Source,
    parse_producer,
    parse_source,
)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@dataclass
class FileEntry:
    path: str
    bytes: int
    sha256: str

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "bytes": self.bytes, "sha256": self.sha256}


@dataclass
class ShardEntry:
    """One committed shard: the Parquet file, its MCAP twin, and what they hold."""

    id: int
    rows: int
    episodes: int
    transitions: int
    parquet: FileEntry
    mcap: FileEntry | None
    # CRC-32 of the Parquet footer, whose row-group CRC-32s readers check on every decode
    # (dlo_data/store/checksums.py); None for shards written before read checksums existed.
    footer_crc32: int | None = None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "id": self.id,
            "rows": self.rows,
            "episodes": self.episodes,
            "transitions": self.transitions,
            "parquet": self.parquet.to_dict(),
            "mcap": self.mcap.to_dict() if self.mcap else None,
        }
        if self.footer_crc32 is not None:
            d["footer_crc32"] = self.footer_crc32
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ShardEntry:
        return cls(
            id=int(d["id"]),
            rows=int(d["rows"]),
            episodes=int(d["episodes"]),
            transitions=int(d["transitions"]),
            parquet=FileEntry(**d["parquet"]),
            mcap=FileEntry(**d["mcap"]) if d.get("mcap") else None,
            footer_crc32=(int(d["footer_crc32"]) if d.get("footer_crc32") is not None
                          else None),
        )


@dataclass
class EpisodeIndex:
    """Columnar episode index: episode id -> shard, first row, row count, source, rope."""

    id: list[int] = field(default_factory=list)
    shard: list[int] = field(default_factory=list)
    row: list[int] = field(default_factory=list)
    rows: list[int] = field(default_factory=list)
    source: list[str] = field(default_factory=list)
    rope_id: list[str] = field(default_factory=list)
    recipe_id: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.id)

    def append(
        self, eid: int, shard: int, row: int, rows: int, source: str, rope: str, recipe: str
    ) -> None:
        self.id.append(int(eid))
        self.shard.append(int(shard))
        self.row.append(int(row))
        self.rows.append(int(rows))
        self.source.append(source)
        self.rope_id.append(rope)
        self.recipe_id.append(recipe)

    def to_dict(self) -> dict[str, list]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict[str, list]) -> EpisodeIndex:
        keys = cls().__dict__.keys()
        return cls(**{k: list(d.get(k, [])) for k in keys})


_KNOWN_KEYS = {
    "format", "schema_version", "producer", "source", "rules", "created", "updated", "totals",
    "shards", "episodes", "episode_meta", "events", "stats",
}


@dataclass
class Manifest:
    schema_version: str
    producer: dict[str, Any]
    source: dict[str, Any]
    rules: dict[str, Any]
    shards: list[ShardEntry] = field(default_factory=list)
    episodes: EpisodeIndex = field(default_factory=EpisodeIndex)
    stats: dict[str, Any] = field(default_factory=dict)
    events: dict[str, Any] = field(default_factory=dict)
    episode_meta: dict[str, Any] = field(default_factory=dict)
    created: str = field(default_factory=_now)
    updated: str = field(default_factory=_now)
    extra: dict[str, Any] = field(default_factory=dict)  # unknown top-level keys, kept verbatim
    # as read from disk, not written back: the file it came from (named by errors) and its
    # `totals` block (validate compares it with the shard entries; to_dict writes fresh totals)
    file: str | None = field(default=None, compare=False, repr=False)
    recorded_totals: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def provenance(self) -> Source:
        """`source` typed: `SimSource`, `RealSource`, `ReleaseSource` (or `OtherSource`)."""
        return parse_source(self.source)

    @property
    def producer_info(self) -> Producer:
        """`producer` typed: tool, version, command or stage, device, worlds, engine versions."""
        return parse_producer(self.producer)

    @property
    def action_rules(self) -> ActionRules:
        """`rules` as the one rules type (unknown keys ignored, missing ones the defaults)."""
        return ActionRules.from_dict(self.rules)

    @property
    def is_release(self) -> bool:
        """Made by `dlo-data release` (source.kind "release")."""
        return isinstance(self.provenance, ReleaseSource)

    def split_ids(self, split: str) -> list[int] | None:
        """Episode ids of `split` (None: no such split); see `split_episode_ids`."""
        return split_episode_ids(self.extra.get("splits"), self.provenance, split,
                                 file=self.file)

    @property
    def splits(self) -> dict[str, list[int]]:
        """Episode ids of every split the manifest names ({} for a plain dataset)."""
        names = dict.fromkeys(_split_names(self.extra.get("splits"), self.provenance))
        found = {n: self.split_ids(n) for n in names}
        return {n: ids for n, ids in found.items() if ids is not None}

    @property
    def recipe_or_kind(self) -> str | None:
        """What made the dataset, in one word: the recipe's name, else the source kind."""
        p = self.provenance
        return getattr(p, "recipe_name", None) or p.kind

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_transitions(self) -> int:
        return sum(s.transitions for s in self.shards)

    @property
    def n_rows(self) -> int:
        return sum(s.rows for s in self.shards)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT_NAME,
            "schema_version": self.schema_version,
            "producer": self.producer,
            "source": self.source,
            "rules": self.rules,
            "created": self.created,
            "updated": self.updated,
            "totals": {
                "episodes": self.n_episodes,
                "transitions": self.n_transitions,
                "rows": self.n_rows,
                "shards": len(self.shards),
            },
            "shards": [s.to_dict() for s in self.shards],
            "episodes": self.episodes.to_dict(),
            "episode_meta": self.episode_meta,
            "events": self.events,
            "stats": self.stats,
            **self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, file: str | None = None) -> Manifest:
        if d.get("format") != FORMAT_NAME:
            raise DatasetCorruptError(f"not a {FORMAT_NAME} manifest (format field)", file=file)
        check_readable(d.get("schema_version", "?"), file=file)
        parse_source(d.get("source", {}), file)  # provenance checked on load, kept as written
        parse_producer(d.get("producer", {}), file)  # likewise the producer block
        try:
            return cls(
                schema_version=d["schema_version"],
                producer=d.get("producer", {}),
                source=d.get("source", {}),
                rules=d.get("rules", {}),
                shards=[ShardEntry.from_dict(s) for s in d.get("shards", [])],
                episodes=EpisodeIndex.from_dict(d.get("episodes", {})),
                stats=d.get("stats", {}),
                events=d.get("events", {}),
                episode_meta=d.get("episode_meta", {}),
                created=d.get("created", ""),
                updated=d.get("updated", ""),
                extra={k: v for k, v in d.items() if k not in _KNOWN_KEYS},
                file=file,
                recorded_totals=dict(d["totals"]) if isinstance(d.get("totals"), dict) else {},
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetCorruptError(f"malformed manifest: {exc!r}", file=file) from exc

    def save(self, root: Path) -> None:
        self.updated = _now()
        data = json.dumps(self.to_dict(), indent=1, sort_keys=False).encode()
        write_bytes_atomic(root / MANIFEST, data)


def _ids(v: Any, where: str, file: str | None) -> list[int] | None:
    """The episode ids a split entry lists: a list, or {"episode_ids": [...]} (a release) or
    {"episodes": [...]}; None when it lists none; an id that is not an integer is an error."""
    if isinstance(v, Mapping):
        v = v.get("episode_ids", v.get("episodes"))
    if not isinstance(v, (list, tuple)):
        return None
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not float(x).is_integer():
            raise DatasetCorruptError(f"malformed manifest: {where} must list integer episode "
                                      f"ids, not {x!r:.40}", file=file)
        out.append(int(x))
    return out


def _release_splits(source: Source) -> Mapping[str, Any]:
    """`source.release.splits`: typed for a release; a release block written by hand into
    another kind of source (tests and scripts do) is read the same way."""
    if isinstance(source, ReleaseSource):
        return source.release.splits if source.release is not None else {}
    rel = source.raw.get("release")
    splits = rel.get("splits") if isinstance(rel, Mapping) else None
    return splits if isinstance(splits, Mapping) else {}


def _split_names(top: Any, source: Source) -> list[str]:
    names = list(top) if isinstance(top, Mapping) else []
    for config in _release_splits(source).values():
        if isinstance(config, Mapping):
            names += list(config)
    return [str(n) for n in names]


def split_episode_ids(top: Any, source: Source, split: str, *,
                      file: str | None = None) -> list[int] | None:
    """Episode ids of `split`, parsed here only: a top-level `splits` block {split: ids} wins;
    else a release's `source.release.splits` {config: {split: {episode_ids: [...]}}}, every
    config that has the split (all must list ids). None when neither names it."""
    if isinstance(top, Mapping) and split in top:
        return _ids(top[split], f"splits.{split}", file)
    by_config = _release_splits(source)
    found = [_ids(c[split], f"source.release.splits.{name}.{split}", file)
             for name, c in by_config.items() if isinstance(c, Mapping) and split in c]
    if found and all(f is not None for f in found):
        return [i for f in found for i in f]  # type: ignore[union-attr]
    return None


def is_release_folder(root: Path) -> bool:
    """Does `root` hold a release's manifest (source.kind "release")? Read bounded and not
    checked further, so a damaged release is still one (`--overwrite` may replace it, `verify`
    reports what is wrong); no readable manifest is not a release."""
    from dlo_data.errors import DloDataError
    from dlo_data.store.jsonread import MANIFEST_MAX_BYTES, read_json

    try:
        doc = read_json(root / MANIFEST, what="manifest", max_bytes=MANIFEST_MAX_BYTES)
    except DloDataError:
        return False
    source = doc.get("source") if isinstance(doc, dict) else None
    return isinstance(source, dict) and source.get("kind") == "release"


def load_manifest(root: Path) -> Manifest:
    path = root / MANIFEST
    if not root.exists():
        raise DatasetCorruptError("dataset folder does not exist", file=str(root))
    if not path.exists():
        raise DatasetCorruptError(f"no {MANIFEST}: not a dlo-data dataset", file=str(root))
    return Manifest.from_dict(read_manifest_doc(root), file=str(path))


def read_manifest_doc(root: Path) -> dict[str, Any]:
    """The manifest as parsed JSON, structure checked (schemas/manifest-v1.json) and format and
    schema version readable; every way it can be wrong is one `DatasetCorruptError` line."""
    from dlo_data.store.jsonread import MANIFEST_MAX_BYTES, read_json
    from dlo_data.store.manifest_check import structure_problems

    path = root / MANIFEST
    doc = read_json(path, what="manifest", max_bytes=MANIFEST_MAX_BYTES)
    if isinstance(doc, dict) and doc.get("format") != FORMAT_NAME:
        raise DatasetCorruptError(f"not a {FORMAT_NAME} manifest (format field)", file=str(path))
    if isinstance(doc, dict) and isinstance(doc.get("schema_version"), str):
        check_readable(doc["schema_version"], file=str(path))  # a newer major: say that first
    problems = structure_problems(doc)
    if problems:
        more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
        raise DatasetCorruptError(f"malformed manifest: {problems[0]}{more}", file=str(path))
    return doc
