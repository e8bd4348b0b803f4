"""The ingest run: recordings -> reader -> checked episode records -> store writer -> summary.

A recording is all or nothing: its episodes are read and checked against the writer's rules
before the first one is handed to the writer, so a bad recording is reported and skipped
(`strict` stops at the first) and never half-written. Recordings may be read in worker processes;
episodes are numbered in recording order so the result does not depend on the worker count.

Commits happen only between recordings (after the first recording `commit_every_s` after the last
commit, or when a shard's worth is buffered), so a kill loses at most the recordings read since the
last commit and `resume` (`dlo_data.ingest.resume`) skips exactly the recordings committed.
"""

from __future__ import annotations

import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.checks import Problem, check_record
from dlo_data.errors import DloDataError
from dlo_data.inflight import in_order
from dlo_data.ingest.action_hook import HOOK_LAYOUTS, load_hook
from dlo_data.ingest.base import IngestContext, Recording, Rejection
from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.formats import detect_format, reader
from dlo_data.ingest.notes import recording_notes
from dlo_data.ingest.reasons import explain
from dlo_data.ingest.resume import CommittedRecordings, fingerprint, recording_files
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.ingest.state_rules import rule_hint as state_rule_hint
from dlo_data.jobs import die_with_parent
from dlo_data.records import ActionRules, EpisodeRecord

DEFAULT_COMMIT_EVERY_S = 10.0
RECORDED_STATES = ("tuples", "states")  # layouts whose states are read, never perceived


MAX_REJECTION_DETAILS = 20  # per reason in the manifest's events (counts are always kept)


@dataclass(frozen=True)
class IngestOptions:
    perception: str = "default"
    rope: str | None = None
    strict: bool = False
    profile: RopeProfile = field(default_factory=RopeProfile)


@dataclass
class RecordingOutcome:
    """What one recording gave: its episodes (local ids) or the error that skipped it."""

    recording: Recording
    episodes: list[EpisodeRecord] = field(default_factory=list)
    frames: int = 0
    rejections: list[Rejection] = field(default_factory=list)
    warned: dict[str, int] = field(default_factory=dict)
    notes: list[tuple[str, str]] = field(default_factory=list)  # (kind, message), kept anyway
    error: str | None = None
    error_reason: str | None = None


@dataclass
class IngestSummary:
    format: str
    src: str
    out: str
    recordings: int = 0
    recordings_ok: int = 0
    episodes: int = 0
    transitions: int = 0
    frames: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    warned: Counter[str] = field(default_factory=Counter)
    rejections: list[Rejection] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (recording, message)
    resumed: int = 0  # recordings found already committed (resume) and not read again
    examples: dict[str, Rejection] = field(default_factory=dict)  # reason -> first rejection
    notes: list[tuple[str, str, str]] = field(default_factory=list)  # (recording, kind, message)

    def reasons(self) -> dict[str, dict[str, Any]]:
        """Every rejection reason: its count, what it means and its first example."""
        out: dict[str, dict[str, Any]] = {}
        for reason, n in sorted(self.rejected.items()):
            ex = self.examples.get(reason)
            out[reason] = {"count": n, "meaning": explain(reason), "example": None if ex is None
                           else {"file": ex.file, "frame": ex.frame, "message": ex.message}}
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": self.format, "src": self.src, "out": self.out,
            "recordings": self.recordings, "recordings_ok": self.recordings_ok,
            "recordings_skipped": len(self.skipped),
            "recordings_already_committed": self.resumed, "episodes": self.episodes,
            "transitions": self.transitions, "frames": self.frames,
            "rejected": dict(self.rejected), "rejected_reasons": self.reasons(),
            "perception_warn": dict(self.warned),
            "skipped": [{"recording": r, "error": m} for r, m in self.skipped],
            "notes": [{"recording": r, "kind": k, "message": m} for r, k, m in self.notes],
        }

    def table(self) -> str:
        """The closing table of `dlo-data ingest`."""
        rows = [
            ("recordings", f"{self.recordings_ok} ingested, {len(self.skipped)} skipped "
                           f"of {self.recordings}"
                           + (f" ({self.resumed} already committed)" if self.resumed else "")),
            ("episodes", str(self.episodes)),
            ("transitions", str(self.transitions)),
            ("frames read", str(self.frames)),
            ("frames rejected", str(sum(self.rejected.values()))),
        ]
        rows += [(f"  {reason}", str(n)) for reason, n in sorted(self.rejected.items())]
        if self.warned:
            rows.append(("kept with warnings", str(sum(self.warned.values()))))
            rows += [(f"  {reason}", str(n)) for reason, n in sorted(self.warned.items())]
        width = max(len(k) for k, _ in rows)
        lines = [f"ingest {self.format}: {self.src} -> {self.out}"]
        lines += [f"  {k.ljust(width)}  {v}" for k, v in rows]
        if self.rejected:
            lines.append("  why (each reason, then its first example):")
        for reason, d in self.reasons().items():
            lines.append(f"    {reason} ({d['count']}): {d['meaning']}")
            if reason in self.examples:
                lines.append(f"      e.g. {self.examples[reason]}")
        for rec, msg in self.skipped[:20]:
            lines.append(f"  skipped {rec}: {msg}")
        for rec, _, msg in self.notes[:20]:
            lines.append(f"  note {rec}: {msg}")
        return "\n".join(lines)


def read_recording(
    recording: Recording, options: IngestOptions, rules: ActionRules | None = None
) -> RecordingOutcome:
    """Read and check one recording; never raises for bad input (the outcome says why)."""
    rules = rules or options.profile.rules()
    ctx = IngestContext(perception=options.perception, rope=options.rope, strict=options.strict,
                        profile=options.profile)
    out = RecordingOutcome(recording)
    try:
        episodes = list(reader(recording.format).read(recording, ctx))
        for ep in episodes:
            # a recording that says what it is (a dlo-data LeRobot export) keeps it
            ep.source = ep.meta.get("recorded_source") or options.profile.source
            problems = check_record(ep, rules)
            if problems:
                p = problems[0]
                raise IngestError(f"{p.rule}: {p.message} ({recorded_at(ep, p)})"
                                  f"{rule_hint(p, ep, rules)}",
                                  file=str(recording.path), reason="invalid_record")
        out.episodes = episodes
        out.notes = recording_notes(episodes, rules)
    except DloDataError as e:
        out.error, out.error_reason = str(e), getattr(e, "kind", type(e).__name__)
    except MemoryError:  # a backstop: declared sizes are checked before loading
        out.error = (f"{recording.path}: ran out of memory reading it (an array or image far "
                     "larger than a rope recording?)")
        out.error_reason = "too_large"
    except KeyError as e:  # a library lookup of a field the file does not have
        out.error = f"{recording.path}: missing keys {e}"
        out.error_reason = "missing_keys"
    except Exception as e:  # a library failing on a malformed file: report it, don't trace
        out.error = f"{recording.path}: cannot read ({type(e).__name__}: {e})"
        out.error_reason = "unreadable"
    out.frames = ctx.frames_read
    out.warned = dict(ctx.warned)
    out.rejections = ctx.rejections
    return out


STATE_INDEXED = ("shape", "finite", "spacing", "below_table", "workspace", "timestamps")


def recorded_at(ep: EpisodeRecord, problem: Problem) -> str:
    """Where in the recording's own files a problem of an episode sits: the tuple file (and
    which of its states) or the frame, not the step within the episode after a split."""
    step = problem.step
    if step is None:
        return "whole episode"
    state = problem.rule in STATE_INDEXED
    tuples = ep.meta.get("tuples")
    if isinstance(tuples, list) and tuples:
        if state:
            return f"{tuples[0]}'s s_obs" if step == 0 else f"{tuples[step - 1]}'s s_next"
        return tuples[step] if step < len(tuples) else f"step {step}"
    frames = ep.meta.get("frames")
    if isinstance(frames, list) and frames and isinstance(frames[0], int):
        return f"frame {frames[0] + step}" if state else f"action {frames[0] + step}"
    rows = ep.meta.get("rows")
    if isinstance(rows, list) and rows and isinstance(rows[0], int):
        return f"row {rows[0] + step}"
    return f"step {step}"


def rule_hint(problem: Problem, ep: EpisodeRecord, rules: ActionRules) -> str:
    """What bound a failed rule used and which option fits this rope, for the error message."""
    states = np.asarray(ep.states, dtype=np.float64)
    step = problem.step if problem.step is not None and problem.step < len(states) else 0
    return state_rule_hint(problem.rule, states[step], rules)


Executor = Callable[[list[Recording], IngestOptions], Iterator[RecordingOutcome]]
"""Reads recordings elsewhere (e.g. `dlo_data.distributed.ray_ingest.ray_executor`): given the
recordings and options, yields `read_recording`'s outcomes in recording order. The pipeline is
handed one instead of importing the cluster code, as generation is."""


def _outcomes(
    recordings: list[Recording], options: IngestOptions, workers: int,
    executor: Executor | None = None,
) -> Iterator[RecordingOutcome]:
    """Outcomes in recording order; at most 2 x workers recordings in flight (bounded memory)."""
    if executor is not None:
        yield from executor(recordings, options)
        return
    if workers <= 1 or len(recordings) <= 1:
        for r in recordings:
            yield read_recording(r, options)
        return
    # the workers end with this process: a SIGKILLed ingest left them (and the resource
    # tracker) alive for good, holding the caller's stdout/stderr
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                             initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
        yield from in_order(recordings, lambda r: pool.submit(read_recording, r, options),
                            Future.result, 2 * workers)


def ingest(
    src: str | Path,
    out: str | Path,
    *,
    fmt: str | None = None,
    perception: str = "default",
    rope: str | None = None,
    strict: bool = False,
    workers: int = 1,
    progress: Callable[[RecordingOutcome], None] | None = None,
    on_start: Callable[[int], None] | None = None,
    executor: Executor | None = None,
    resume: bool = False,
    commit_every_s: float = DEFAULT_COMMIT_EVERY_S,
    profile: RopeProfile | None = None,
    source_label: str | None = None,
) -> IngestSummary:
    """Ingest every recording under `src` into a new dataset at `out`.

    `executor` reads the recordings elsewhere instead of in `workers` local processes (e.g.
    `ray_executor("local")` from `dlo_data.distributed.ray_ingest`: one recording per Ray task).
    `resume` continues a dataset an earlier (killed) ingest of the same `src` left at `out`:
    recordings it committed are not read again. `profile` maps another rope's recordings
    (units, point count, table height, sim/real, action hook) and gives the dataset's rules.
    `source_label` is recorded as the source's `src` (and the summary's) instead of `src`'s
    path: `from_arrays` reads from a temporary folder that is gone afterwards.
    Raises IngestError before anything is written for an unknown layout, an empty folder, or an
    existing dataset without `resume`, and at the first bad recording or frame under `strict`
    (episodes of earlier recordings that were already committed stay valid). A new dataset that
    ends with no episode is removed.
    """
    from dlo_data.store.layout import MANIFEST
    from dlo_data.store.writer import DatasetWriter

    src, out = Path(src), Path(out)
    if not src.exists():
        raise IngestError("no such file or folder", file=str(src), reason="missing")
    fmt = detect_format(src) if fmt in (None, "", "auto") else fmt
    module = reader(fmt)
    profile = profile or RopeProfile()
    if profile.action_hook is not None:
        if fmt not in HOOK_LAYOUTS:
            raise IngestError(f"--action-hook applies to the {', '.join(HOOK_LAYOUTS)} "
                              f"layouts, not {fmt}", reason="bad_option")
        load_hook(profile.action_hook)  # a hook that cannot load stops the run before reading
    if src.is_dir() and next(src.iterdir(), None) is None:
        raise IngestError("the folder is empty: no recordings to ingest", file=str(src),
                          reason="empty")
    recordings = module.discover(src)
    if not recordings:
        raise IngestError(f"no {fmt} recordings found (expected {module.DESCRIPTION})",
                          file=str(src), reason="unknown_layout")
    existing = (out / MANIFEST).is_file()
    if existing:  # a live writer on the folder is named before anything else is said about it
        from dlo_data.store.lock import FolderLock

        FolderLock(out).acquire().release()
    if existing and not resume:
        raise IngestError(
            "a dataset already exists here: pass --resume to finish an interrupted ingest of "
            "the same recordings, or choose another --out", file=str(out), reason="exists")
    options = IngestOptions(perception=perception, rope=rope, strict=strict, profile=profile)
    rules = profile.rules()
    summary = IngestSummary(format=fmt, src=source_label or str(src), out=str(out),
                            recordings=len(recordings))
    created = not out.exists()
    source = {"kind": profile.source, "format": fmt, "src": source_label or str(src.resolve()),
              "perception": perception if fmt not in RECORDED_STATES else None,
              "rope": profile.geometry()}
    # Explicit commits: the writer's policy (a shard's worth, `commit_every_s` since the last
    # commit) is applied by the loop below between recordings only, never inside one.
    writer = DatasetWriter(out, producer={"stage": "ingest"}, source=source, rules=rules,
                           resume=existing, commit="explicit",
                           commit_interval_s=commit_every_s)
    if existing:
        _check_resume(writer.manifest, source, rules, out)
    done = CommittedRecordings.from_manifest(writer.manifest)
    keys = _RecordingKeys(getattr(module, "PATTERN", None))
    todo: list[Recording] = []
    for r in recordings:
        state = done.status(r.recording_id, keys(r))
        if state == "done":
            summary.resumed += 1
        elif state == "changed":
            summary.skipped.append((r.recording_id, (
                f"{r.path}: changed since it was ingested into {out} (file sizes or times "
                "differ); its old episodes stay, ingest the new version into another --out")))
        else:
            todo.append(r)
    if on_start is not None:
        on_start(len(todo))
    next_id = max(writer.committed_episode_ids, default=-1) + 1
    try:
        with writer:
            for outcome in _outcomes(todo, options, workers, executor):
                _account(summary, outcome)
                rid, key = outcome.recording.recording_id, keys(outcome.recording)
                for rej in outcome.rejections:
                    _record_rejection(writer, rej)
                if outcome.error is not None:
                    if strict:
                        raise IngestError(outcome.error, reason=outcome.error_reason or "bad")
                    writer.record_event("skipped_recording", detail={
                        "recording": rid, "recording_key": key, "error": outcome.error})
                elif not outcome.episodes:
                    writer.record_event("empty_recording", detail={
                        "recording": rid, "recording_key": key})
                for kind, msg in outcome.notes if outcome.error is None else []:
                    writer.record_event(f"note:{kind}", detail={"recording": rid,
                                                                "message": msg})
                for ep in outcome.episodes if outcome.error is None else []:
                    ep.meta = {**ep.meta, "recording": rid, "recording_key": key,
                               "local_episode": ep.episode_id}
                    ep.episode_id = next_id
                    next_id += 1
                    writer.add(ep)
                if writer.commit_due():  # between recordings: a recording is all or nothing
                    writer.commit()
                if progress is not None:
                    progress(outcome)
    except BaseException:
        if created and not writer.committed_shards:
            shutil.rmtree(out, ignore_errors=True)  # nothing committed: leave no empty dataset
        raise
    if created and summary.episodes == 0:
        shutil.rmtree(out, ignore_errors=True)  # every recording skipped: no empty dataset
    return summary


class _RecordingKeys:
    """recording -> fingerprint of its files, computed once per path (LeRobot episodes share)."""

    def __init__(self, pattern: str | None) -> None:
        self.pattern = pattern
        self._cache: dict[Path, str] = {}

    def __call__(self, r: Recording) -> str:
        if r.path not in self._cache:
            self._cache[r.path] = fingerprint(r.path, recording_files(r, self.pattern))
        return self._cache[r.path]


def _record_rejection(writer: Any, rej: Rejection) -> None:
    """Count every rejection in the manifest; keep the details of the first few per reason."""
    name = f"rejected:{rej.reason}"
    detail = ({"file": rej.file, "frame": rej.frame, "message": rej.message}
              if writer.event_details(name) < MAX_REJECTION_DETAILS else None)
    writer.record_event(name, detail=detail, meaning=explain(rej.reason))


def _check_resume(manifest: Any, source: dict[str, Any], rules: ActionRules, out: Path) -> None:
    """A resume must read the same recordings the same way, under the same rules."""
    old = dict(manifest.source)
    if isinstance(old.get("rope"), dict):  # keys added since it was written take their defaults
        old["rope"] = {**RopeProfile().geometry(), **old["rope"]}
    for key in ("format", "src", "perception", "kind", "rope"):
        if key in old and old.get(key) != source.get(key):
            raise IngestError(
                f"cannot resume: this dataset was ingested with {key}={old.get(key)!r}, not "
                f"{source.get(key)!r}; pass the same SRC and options, or choose another --out",
                file=str(out), reason="resume_mismatch")
    if ActionRules.from_dict(manifest.rules) != rules:
        raise IngestError(
            f"cannot resume: this dataset's rules {manifest.rules} differ from this run's "
            f"{rules.to_dict()}; pass the same rope options, or choose another --out",
            file=str(out), reason="resume_mismatch")


def _account(summary: IngestSummary, outcome: RecordingOutcome) -> None:
    summary.frames += outcome.frames
    summary.rejected.update(r.reason for r in outcome.rejections)
    for r in outcome.rejections:
        summary.examples.setdefault(r.reason, r)
    if outcome.error is None:
        summary.warned.update(outcome.warned)
    if len(summary.rejections) < 1000:
        summary.rejections.extend(outcome.rejections[: 1000 - len(summary.rejections)])
    if outcome.error is not None:
        summary.skipped.append((outcome.recording.recording_id, outcome.error))
        return
    summary.recordings_ok += 1
    summary.notes += [(outcome.recording.recording_id, k, m) for k, m in outcome.notes]
    summary.episodes += len(outcome.episodes)
    summary.transitions += sum(e.n_transitions for e in outcome.episodes)
