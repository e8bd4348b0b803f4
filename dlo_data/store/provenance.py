"""Typed manifest provenance: where a dataset came from, read once and checked on load.

The manifest's `source` block is written by three producers: generation (`SimSource`: recipe,
seed), ingest of recordings (`RealSource`: format, source folder, perception profile, rope) and
`dlo-data release` (`ReleaseSource` with its `ReleaseInfo`: splits, origin, per-input
provenance). Readers use these fields instead of string keys, and a field of the wrong type is
one `DatasetCorruptError` naming the manifest and the field, not a crash later. The
`producer` block (which tool and version wrote the files, with which command, device and engine
versions) is typed the same way (`Producer`). The JSON on
disk does not change: every parsed object keeps the dict it was read from (`raw`), key order
and unknown keys included, and `Manifest.to_dict` writes that dict back.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from dlo_data.errors import DatasetCorruptError

_KIND_NAMES = {str: "a string", int: "an integer", dict: "an object", list: "an array"}


def _get(d: Mapping[str, Any], key: str, kind: type, default: Any, where: str,
         file: str | None, *, nullable: bool = True) -> Any:
    """d[key] when of `kind` (None allowed when `nullable`), else the default when absent."""
    if key not in d:
        return default
    v = d[key]
    if v is None and nullable:
        return None
    ok = isinstance(v, kind) and not (kind is int and isinstance(v, bool))
    if not ok:
        raise DatasetCorruptError(
            f"malformed manifest: {where}.{key} must be {_KIND_NAMES[kind]}, got {v!r:.60}",
            file=file)
    return v


@dataclass(frozen=True)
class SimSource:
    """A generated dataset: the recipe (name, file, every setting, hash) and seed that made it."""

    kind: str
    recipe_name: str | None
    recipe_file: str | None
    recipe_sha256: str | None  # absent in datasets written before the hash was recorded
    recipe: dict[str, Any]
    seed: int | None
    episodes: int | None
    engine: str | None
    raw: dict[str, Any] = field(repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any], file: str | None = None) -> SimSource:
        w = "source"
        return cls(
            kind=d["kind"], recipe_name=_get(d, "recipe_name", str, None, w, file),
            recipe_file=_get(d, "recipe_file", str, None, w, file),
            recipe_sha256=_get(d, "recipe_sha256", str, None, w, file),
            recipe=_get(d, "recipe", dict, {}, w, file) or {},
            seed=_get(d, "seed", int, None, w, file),
            episodes=_get(d, "episodes", int, None, w, file),
            engine=_get(d, "engine", str, None, w, file), raw=d)


@dataclass(frozen=True)
class RealSource:
    """Ingested recordings: their layout, folder, perception profile and rope geometry.

    `kind` is the profile's ("real" for a rig; "sim" for simulated recordings ingested).
    """

    kind: str
    format: str
    src: str | None
    perception: str | None
    rope: dict[str, Any]
    raw: dict[str, Any] = field(repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any], file: str | None = None) -> RealSource:
        w = "source"
        return cls(kind=d["kind"], format=_get(d, "format", str, "", w, file, nullable=False),
                   src=_get(d, "src", str, None, w, file),
                   perception=_get(d, "perception", str, None, w, file),
                   rope=_get(d, "rope", dict, {}, w, file) or {}, raw=d)


@dataclass(frozen=True)
class ReleaseInfo:
    """The `release` block of a release manifest: what the card, `verify` and loaders read."""

    name: str
    version: str
    pretty_name: str | None
    license: str | None
    repo_id: str | None
    configs: list[str]
    splits: dict[str, dict[str, dict[str, Any]]]  # config -> split -> files, episodes, ...
    split_rule: dict[str, Any]
    split_warnings: list[Any]
    rules: dict[str, dict[str, Any]]  # config -> ActionRules as a dict
    origin: dict[str, list[Any]]  # input name and original episode id of every episode
    provenance: dict[str, Any]  # tool, seeds, inputs (each input's source, rules, events)
    raw: dict[str, Any] = field(repr=False, compare=False)

    @property
    def inputs(self) -> list[dict[str, Any]]:
        return list(self.provenance.get("inputs") or [])

    @classmethod
    def from_dict(cls, d: dict[str, Any], file: str | None = None) -> ReleaseInfo:
        w = "source.release"
        return cls(
            name=_get(d, "name", str, "", w, file, nullable=False),
            version=_get(d, "version", str, "", w, file, nullable=False),
            pretty_name=_get(d, "pretty_name", str, None, w, file),
            license=_get(d, "license", str, None, w, file),
            repo_id=_get(d, "repo_id", str, None, w, file),
            configs=_get(d, "configs", list, [], w, file) or [],
            splits=_get(d, "splits", dict, {}, w, file) or {},
            split_rule=_get(d, "split_rule", dict, {}, w, file) or {},
            split_warnings=_get(d, "split_warnings", list, [], w, file) or [],
            rules=_get(d, "rules", dict, {}, w, file) or {},
            origin=_get(d, "origin", dict, {}, w, file) or {},
            provenance=_get(d, "provenance", dict, {}, w, file) or {}, raw=d)


@dataclass(frozen=True)
class ReleaseSource:
    """A release: its name and version, and the release block."""

    kind: str
    name: str
    version: str
    release: ReleaseInfo | None  # None only in a damaged manifest (`release_block` says so)
    raw: dict[str, Any] = field(repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any], file: str | None = None) -> ReleaseSource:
        rel = _get(d, "release", dict, None, "source", file)
        return cls(kind=d["kind"], name=_get(d, "name", str, "", "source", file, nullable=False),
                   version=_get(d, "version", str, "", "source", file, nullable=False),
                   release=ReleaseInfo.from_dict(rel, file) if rel else None, raw=d)


@dataclass(frozen=True)
class OtherSource:
    """Any other producer (a test, a script writing with `DatasetWriter` directly)."""

    kind: str | None
    raw: dict[str, Any] = field(repr=False, compare=False)


Source = SimSource | RealSource | ReleaseSource | OtherSource


@dataclass(frozen=True)
class Producer:
    """The manifest's `producer` block: what wrote the files, and how.

    Every writer records `tool` and `version`; generation adds `command`, `device`, `worlds`
    (and `mode`, `actors` on Ray) and the Newton and Warp versions, ingest and release their
    `stage`.
    `verify --resimulate` compares its device with `device`; `info` prints tool and version.
    Any field may be absent in an older manifest; unknown keys stay in `raw`.
    """

    tool: str | None
    version: str | None
    command: str | None
    stage: str | None
    mode: str | None
    device: str | None
    worlds: int | None
    actors: int | None
    newton: str | None
    warp: str | None
    raw: dict[str, Any] = field(repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, file: str | None = None) -> Producer:
        raw = d if isinstance(d, dict) else dict(d or {})
        w = "producer"
        text = {k: _get(raw, k, str, None, w, file)
                for k in ("tool", "version", "command", "stage", "mode", "device", "newton",
                          "warp")}
        return cls(**text, worlds=_get(raw, "worlds", int, None, w, file),
                   actors=_get(raw, "actors", int, None, w, file), raw=raw)


def parse_producer(d: Mapping[str, Any] | None, file: str | None = None) -> Producer:
    """The typed view of a manifest's `producer` block (raises on a field of the wrong type)."""
    return Producer.from_dict(d, file)


def parse_source(d: Mapping[str, Any] | None, file: str | None = None) -> Source:
    """The typed view of a manifest's `source` block (raises on a field of the wrong type)."""
    raw = d if isinstance(d, dict) else dict(d or {})
    kind = _get(raw, "kind", str, None, "source", file)
    if kind == "release":
        return ReleaseSource.from_dict(raw, file)
    if "format" in raw:  # ingest writes the recordings' layout; generation never does
        return RealSource.from_dict(raw, file)
    if kind == "sim":
        return SimSource.from_dict(raw, file)
    return OtherSource(kind=kind, raw=raw)
