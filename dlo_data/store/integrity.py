"""Manifest-vs-files checks shared by `open_dataset` (raise the first) and `validate` (list all).

Keeping one implementation means the reader and the validator name a fault in the same words.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from dlo_data.errors import SchemaVersionError
from dlo_data.store.atomic import sha256_file
from dlo_data.store.layout import MANIFEST, TMP_PREFIX, WRITER_LOCK
from dlo_data.store.manifest import Manifest, ShardEntry
from dlo_data.store.shard_reader import ShardOpenError, ShardReader

# Files a dataset folder may hold beside its shards (a release adds a card and checksums).
# The writer's lock file stays between writers (store/lock.py says why).
ALLOWED_EXTRA = {"README.md", "checksums.sha256", ".gitattributes", WRITER_LOCK}
# .cache/ holds huggingface_hub's resume state of an interrupted `release --push`.
ALLOWED_EXTRA_DIRS = ("meta/", "figures/", "recipes/", "profiles/", ".cache/")
_SHARD_NAME = re.compile(r"^(data/shard-\d{5}\.parquet|mcap/shard-\d{5}\.mcap)$")


@dataclass
class Violation:
    rule: str
    message: str
    file: str | None = None
    episode: int | None = None
    step: int | None = None
    severity: str = "error"  # "warning": reported, does not fail validation

    def __str__(self) -> str:
        where = [x for x in (self.file,) if x]
        if self.episode is not None:
            where.append(f"episode {self.episode}")
        if self.step is not None:
            where.append(f"step {self.step}")
        tag = self.rule if self.severity == "error" else f"{self.rule}, warning"
        return f"[{tag}] {', '.join(where)}: {self.message}" if where else (
            f"[{tag}] {self.message}")


def file_violations(root: Path, m: Manifest, *, hash_files: bool = True) -> Iterator[Violation]:
    """Missing, extra, wrong-size and (optionally) wrong-checksum files."""
    named = {MANIFEST}
    for s in m.shards:
        for entry in (s.parquet, s.mcap):
            if entry is None:
                continue
            named.add(entry.path)
            p = root / entry.path
            if not p.exists():
                yield Violation("file_missing", "shard named in the manifest is missing",
                                entry.path)
                continue
            size = p.stat().st_size
            if size != entry.bytes:
                yield Violation("file_size", f"{size} B on disk, the manifest says {entry.bytes} B "
                                "(truncated or replaced)", entry.path)
            elif hash_files and sha256_file(p) != entry.sha256:
                yield Violation("file_sha256", "sha256 differs from the manifest (corrupted)",
                                entry.path)
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        if rel in named or rel in ALLOWED_EXTRA or rel.startswith(ALLOWED_EXTRA_DIRS):
            continue
        if p.name.startswith(TMP_PREFIX):
            yield Violation("leftover_tmp", "temporary file of an interrupted commit (ignored; "
                            "resuming the writer removes it)", rel, severity="warning")
        elif _SHARD_NAME.match(rel):
            yield Violation("uncommitted_shard", "shard file not yet recorded in the manifest by "
                            "an interrupted writer (ignored; resuming removes it)", rel,
                            severity="warning")
        else:
            yield Violation("file_extra", "file not named in the manifest", rel)


def footer_violations(root: Path, m: Manifest,
                      open_shard: Callable[[ShardEntry], ShardReader] | None = None
                      ) -> Iterator[Violation]:
    """Every Parquet footer readable, of a schema version this reader accepts and, where the
    manifest records one, matching its CRC-32 (a few KB read per shard); its row count equal
    to the shard entry's and to the rows the episode index places in it (an episode dropped
    from the index opened as 39 of 40 episodes, issue 33). A shard without read checksums
    (written before them) is a warning: its corruption reads silently wrong.

    `open_shard` (the reader's block source) opens each shard and keeps it for the reads that
    follow, so a footer is checked once per open; without it each is opened and closed here."""
    from dlo_data.store.checksums import ROW_GROUP_KEY

    indexed: dict[int, int] = {}
    for sid, n in zip(m.episodes.shard, m.episodes.rows):
        indexed[sid] = indexed.get(sid, 0) + n
    for s in m.shards:
        p = root / s.parquet.path
        if not p.exists():
            continue
        try:
            reader = (open_shard(s) if open_shard is not None else
                      ShardReader(p, footer_crc32=s.footer_crc32, name=s.parquet.path))
        except SchemaVersionError as exc:
            yield Violation("schema_version", exc.reason, s.parquet.path)
            continue
        except ShardOpenError as exc:
            yield Violation(exc.rule, exc.reason, s.parquet.path)
            continue
        rows, kv = reader.num_rows, reader.metadata.metadata or {}
        if open_shard is None:
            reader.close()
        if rows != s.rows:
            yield Violation("shard_totals", f"the file holds {rows} rows, its manifest entry "
                            f"says {s.rows}", s.parquet.path)
        elif indexed.get(s.id, 0) != rows:
            yield Violation("episode_index", f"the episode index places {indexed.get(s.id, 0)} "
                            f"rows in this shard, which holds {rows} (an episode missing from "
                            "or added to the index)", s.parquet.path)
        if s.footer_crc32 is None and ROW_GROUP_KEY.encode() not in kv:
            yield Violation("no_read_checksums", "written before read checksums: a corrupted "
                            "byte in it reads silently wrong (dlo-data validate checks its "
                            "sha256)", s.parquet.path, severity="warning")
