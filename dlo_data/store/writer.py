"""The dataset writer: takes whole episode records, commits them shard by shard.

One writer per folder: the writer holds an OS lock on the folder from construction to close()
(store/lock.py), so a second writer refuses instead of overwriting the first's manifest.

Commit protocol per shard: Parquet and MCAP written under temporary names, fsynced, renamed into
place, then the manifest (the commit record) replaced atomically. A crash at any point leaves the
previous manifest and every shard it names intact; stale temporaries are removed on reopen.

Commit policy (the writer's, in one place, `commit_due`): a shard's worth buffered
(`target_shard_bytes`), or `commit_interval_s` on the clock, or - with `commit_budget_s` - as many
rows as the last commit wrote in that many seconds (so a stop never waits long for its last
commit). `commit="auto"` applies it inside `add`; `commit="explicit"` never commits on its own:
the caller commits at its own safe points (ingest between recordings, so a recording is never
split across a commit; Ray after each unit) and asks `commit_due()` whether the policy says so.

The manifest is the writer's: `writer.manifest` is there to read; producer fields, events and
episode metadata go in through `set_producer`, `record_event` and `set_episode_meta`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from dlo_data import __version__
from dlo_data.checks import check_record
from dlo_data.errors import DloDataError, InvalidRecordError
from dlo_data.records import ActionRules, EpisodeRecord
from dlo_data.schema import current_schema
from dlo_data.store.arrow_table import records_to_table
from dlo_data.store.atomic import remove_quietly, remove_stale_tmp
from dlo_data.store.layout import (
    MANIFEST,
    MCAP_DIR,
    PARQUET_DIR,
    mcap_shard_path,
    parquet_shard_path,
)
from dlo_data.store.lock import FolderLock
from dlo_data.store.manifest import Manifest, ShardEntry, load_manifest
from dlo_data.store.oserrors import one_line_os_errors
from dlo_data.store.shard_sink import (
    BYTES_PER_ROW,
    DEFAULT_ROW_GROUP_BYTES,
    DEFAULT_SHARD_BYTES,
    write_shard,
)
from dlo_data.store.statistics import StatsAccumulator

__all__ = ["DEFAULT_ROW_GROUP_BYTES", "DEFAULT_SHARD_BYTES", "DatasetWriter"]

CommitMode = Literal["auto", "explicit"]
COMMIT_MODES = ("auto", "explicit")
# With a commit budget: rows buffered before the first commit (before any commit was timed), and
# the fewest a budget may shrink the buffer to (tiny shards cost more than they save).
FIRST_COMMIT_ROWS = 20_000
MIN_COMMIT_ROWS = 5_000


class DatasetWriter:
    """Append episodes to a dataset folder; use as a context manager."""

    def __init__(
        self,
        root: str | Path,
        *,
        producer: dict[str, Any] | None = None,
        source: dict[str, Any] | None = None,
        rules: ActionRules | None = None,
        resume: bool = False,
        overwrite: bool = False,
        target_shard_bytes: int = DEFAULT_SHARD_BYTES,
        row_group_bytes: int = DEFAULT_ROW_GROUP_BYTES,
        commit_interval_s: float = 60.0,
        write_mcap: bool = True,
        checksums: bool = True,
        mcap_encoding: str = "protobuf",
        commit: CommitMode = "auto",
        commit_budget_s: float | None = None,
    ) -> None:
        if commit not in COMMIT_MODES:
            raise ValueError(f"commit mode {commit!r}: one of {', '.join(COMMIT_MODES)}")
        self.commit_mode: CommitMode = commit
        self.commit_budget_s = commit_budget_s
        self._budget_rows = FIRST_COMMIT_ROWS
        self._last_commit = time.monotonic()
        self.root = Path(root)
        self.schema = current_schema()
        self.target_shard_bytes = target_shard_bytes
        self.row_group_bytes = row_group_bytes
        self.commit_interval_s = commit_interval_s
        self.write_mcap = write_mcap
        from dlo_data.store.mcap_shard import ENCODINGS

        if mcap_encoding not in ENCODINGS:
            raise ValueError(f"MCAP encoding {mcap_encoding!r}: one of {', '.join(ENCODINGS)}")
        self.mcap_encoding = mcap_encoding  # "protobuf" (Foxglove's schemas) or "json"
        self.checksums = checksums  # row-group CRC-32s checked on every read (store/checksums)
        self._buffer: list[EpisodeRecord] = []
        self._buffer_rows = 0
        self._buffer_since: float | None = None
        self._broken = ""  # why a manifest commit failed; the writer then refuses to go on
        # One writer per folder, from before the first look at the manifest to close().
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DloDataError(f"cannot create the dataset folder ({exc.strerror})",
                               file=str(self.root)) from exc
        self._lock = FolderLock(self.root).acquire()
        try:
            with one_line_os_errors(file=self.root):
                self._open(producer, source, rules, resume=resume, overwrite=overwrite)
        except BaseException:
            self._lock.release()
            raise

    def _open(
        self,
        producer: dict[str, Any] | None,
        source: dict[str, Any] | None,
        rules: ActionRules | None,
        *,
        resume: bool,
        overwrite: bool,
    ) -> None:
        manifest_path = self.root / MANIFEST
        if manifest_path.exists() and not (resume or overwrite):
            raise DloDataError(
                "a dataset already exists here; pass --resume (resume=True) to continue it or "
                "choose another output folder",
                file=str(self.root),
            )
        if manifest_path.exists() and resume:
            self.manifest = load_manifest(self.root)
            remove_stale_tmp(self.root)
            self._remove_uncommitted_shards()
            self.rules = ActionRules.from_dict(self.manifest.rules)
            self._check_resume_source(source)
        else:
            if overwrite and self.root.exists():
                self._clear()
            self.root.mkdir(parents=True, exist_ok=True)
            self.rules = rules or ActionRules()
            self.manifest = Manifest(
                schema_version=self.schema.version,
                producer={"tool": "dlo-data", "version": __version__, **(producer or {})},
                source=dict(source or {}),
                rules=self.rules.to_dict(),
            )
        (self.root / PARQUET_DIR).mkdir(exist_ok=True)
        (self.root / MCAP_DIR).mkdir(exist_ok=True)
        self._ids = set(self.manifest.episodes.id)
        self._stats = self._committed_stats()
        if not manifest_path.exists():
            self.manifest.save(self.root)

    # -- public API -------------------------------------------------------------------------
    @property
    def committed_episode_ids(self) -> set[int]:
        return set(self.manifest.episodes.id)

    @property
    def committed_shards(self) -> int:
        """Shards the manifest names (on disk, committed)."""
        return len(self.manifest.shards)

    def set_producer(self, **fields: Any) -> None:
        """Producer fields (worlds, device, engine versions...) into the manifest, saved at the
        next commit; `tool` and `version` are the writer's own."""
        mine = {"tool", "version"} & fields.keys()
        if mine:
            raise ValueError(f"producer field(s) {sorted(mine)} are set by the writer")
        self.manifest.producer.update(fields)

    def commit_due(self) -> bool:
        """Does the commit policy say commit now? A shard's worth buffered, the commit interval
        passed (auto: since the oldest buffered episode; explicit: since the last commit, so
        events recorded while no episode comes are saved too), or the commit budget's rows."""
        now = time.monotonic()
        rows = self._buffer_rows
        if rows * BYTES_PER_ROW >= self.target_shard_bytes:
            return True
        if self.commit_budget_s is not None and rows >= self._budget_rows:
            return True
        since = self._last_commit if self.commit_mode == "explicit" else self._buffer_since
        return since is not None and now - since >= self.commit_interval_s

    def add(self, record: EpisodeRecord) -> None:
        """Validate one episode and buffer it; commits a shard when the buffer is full or old."""
        problems = check_record(record, self.rules)
        if problems:
            p = problems[0]
            more = f" (+{len(problems) - 1} more problems)" if len(problems) > 1 else ""
            raise InvalidRecordError(
                f"{p.rule}: {p.message}{more}; nothing written",
                file=str(self.root), episode=record.episode_id, step=p.step,
            )
        if record.episode_id in self._ids:
            raise InvalidRecordError(
                "episode id already in this dataset; nothing written",
                file=str(self.root), episode=record.episode_id,
            )
        self._ids.add(record.episode_id)
        self._buffer.append(record)
        self._buffer_rows += record.states.shape[0]
        if self._buffer_since is None:
            self._buffer_since = time.monotonic()
        if self.commit_mode == "auto" and self.commit_due():
            self.commit()

    def add_many(self, records: Iterable[EpisodeRecord]) -> None:
        for r in records:
            self.add(r)

    def record_event(self, name: str, count: int = 1, detail: dict[str, Any] | None = None,
                     *, meaning: str | None = None) -> None:
        """Count an event (e.g. a regenerated episode) in the manifest at the next commit;
        `meaning` is a line saying what the event is (kept once per name)."""
        ev = self.manifest.events.setdefault(name, {"count": 0, "details": []})
        ev["count"] += count
        if detail is not None and len(ev["details"]) < 10_000:
            ev["details"].append(detail)
        if meaning is not None:
            ev["meaning"] = meaning

    def event_details(self, name: str) -> int:
        """How many details the manifest keeps for event `name` (0 for an unseen one)."""
        return len((self.manifest.events.get(name) or {}).get("details", []))

    def set_episode_meta(self, episode_id: int, meta: dict[str, Any]) -> None:
        self.manifest.episode_meta[str(episode_id)] = meta

    def commit(self) -> ShardEntry | None:
        """Write the buffered episodes as one shard and record it in the manifest.

        A storage error (a full disk, EIO) is one `StorageError` line; what was committed
        before stays committed, and this shard leaves no file behind (`write_shard`)."""
        if not self._lock.held:
            raise DloDataError("this writer is closed (its folder lock is given up); open a new "
                               "one with resume to add more", file=str(self.root))
        if self._broken:  # its manifest in memory may differ from the one on disk
            raise DloDataError(f"this writer failed to commit earlier ({self._broken}); open a "
                               "new one with resume to go on from what is committed",
                               file=str(self.root))
        t0 = time.monotonic()
        rows = self._buffer_rows
        with one_line_os_errors(file=self.root):
            entry = self._commit()
        self._last_commit = now = time.monotonic()
        if self.commit_budget_s is not None and entry is not None and now > t0:
            # the next commit comes at what this one wrote in the budget
            self._budget_rows = max(MIN_COMMIT_ROWS, int(rows / (now - t0) * self.commit_budget_s))
        return entry

    def _commit(self) -> ShardEntry | None:
        if not self._buffer:
            self.manifest.save(self.root)  # events may have changed
            return None
        records = sorted(self._buffer, key=lambda r: r.episode_id)
        shard_id = max((s.id for s in self.manifest.shards), default=-1) + 1
        entry = write_shard(
            self.root, shard_id, records_to_table(records, self.schema), records,
            parquet_path=parquet_shard_path(shard_id),
            mcap_path=mcap_shard_path(shard_id) if self.write_mcap else None,
            metadata={"dlo_data.shard_id": str(shard_id)},
            row_group_bytes=self.row_group_bytes, checksums=self.checksums,
            mcap_encoding=self.mcap_encoding,
        )
        try:
            self._record(records, shard_id, entry)
        except BaseException as exc:
            self._broken = f"{type(exc).__name__}: {exc}"
            self._drop_unrecorded_shard(entry)
            raise
        self._buffer.clear()
        self._buffer_rows = 0
        self._buffer_since = None
        return entry

    def _record(self, records: list[EpisodeRecord], shard_id: int, entry: ShardEntry) -> None:
        """The shard into the manifest, and the manifest onto disk (the commit point)."""
        row = 0
        for rec in records:
            self.manifest.episodes.append(
                rec.episode_id, shard_id, row, rec.states.shape[0],
                rec.source, rec.rope_id, rec.recipe_id,
            )
            if rec.meta:
                self.manifest.episode_meta[str(rec.episode_id)] = rec.meta
            row += rec.states.shape[0]
        self._stats.add_records(records)
        self.manifest.shards.append(entry)
        self.manifest.stats = self._stats.to_dict()
        self.manifest.save(self.root)

    def _drop_unrecorded_shard(self, entry: ShardEntry) -> None:
        """After a failed manifest save, remove the new shard's files unless the manifest on
        disk names them (the replace may have happened before the error, e.g. a failed folder
        fsync); when that cannot be read, they stay for a resumed writer to sort out."""
        try:
            doc = json.loads((self.root / MANIFEST).read_bytes())
            named = {s["parquet"]["path"] for s in doc["shards"]}
        except (OSError, ValueError, KeyError, TypeError, RecursionError):
            return
        if entry.parquet.path not in named:
            for f in (entry.parquet, entry.mcap):
                if f is not None:
                    remove_quietly(self.root / f.path)

    def close(self) -> Manifest:
        """Commit what is buffered and give up the folder's lock."""
        try:
            if self._lock.held:
                self.commit()
        finally:
            self._lock.release()
        return self.manifest

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Episodes already accepted are whole and valid: commit them even when interrupted.
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.close()
        else:
            self._lock.release()

    # -- helpers ----------------------------------------------------------------------------
    def _committed_stats(self) -> StatsAccumulator:
        """The statistics of what is committed: the manifest's block, or, when that is
        malformed or missing while episodes are committed (a damaged or hand-edited manifest),
        recomputed from the shards, with a `stats_rebuilt` event saying why. Folding new
        episodes into a wrong block would commit wrong statistics; crashing on it lost the
        resume (issue 33)."""
        from dlo_data.errors import DatasetCorruptError

        try:
            acc = StatsAccumulator.parse(self.manifest.stats, file=str(self.root / MANIFEST))
            why = "" if acc.episodes == self.manifest.n_episodes else (
                f"stats block counts {acc.episodes} episodes, the index {self.manifest.n_episodes}")
        except DatasetCorruptError as exc:
            acc, why = StatsAccumulator(), exc.reason
        if not why:
            return acc
        from dlo_data.store.reader import open_dataset

        acc = StatsAccumulator()
        for ep in open_dataset(self.root).episodes():
            acc.add_arrays(ep.states, ep.active, ep.index, ep.delta)
        self.record_event("stats_rebuilt", detail={"why": why[:300]})
        return acc

    def _check_resume_source(self, source: dict[str, Any] | None) -> None:
        if not source:
            return
        old = self.manifest.source
        for key in ("recipe_name", "recipe_sha256", "seed", "kind"):
            if key in source and key in old and source[key] != old[key]:
                raise DloDataError(
                    f"cannot resume: this dataset was made with {key}={old[key]!r}, "
                    f"not {source[key]!r}",
                    file=str(self.root / MANIFEST),
                )

    def _remove_uncommitted_shards(self) -> None:
        """Shard files renamed into place by a writer killed before its manifest commit."""
        named = {s.parquet.path for s in self.manifest.shards}
        named |= {s.mcap.path for s in self.manifest.shards if s.mcap}
        for sub, pattern in ((PARQUET_DIR, "shard-*.parquet"), (MCAP_DIR, "shard-*.mcap")):
            for p in (self.root / sub).glob(pattern):
                if f"{sub}/{p.name}" not in named:
                    p.unlink()

    def _clear(self) -> None:
        for sub in (PARQUET_DIR, MCAP_DIR):
            d = self.root / sub
            if d.is_dir():
                for p in d.iterdir():
                    p.unlink()
        m = self.root / MANIFEST
        if m.exists():
            m.unlink()
