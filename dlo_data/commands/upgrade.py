"""`dlo-data upgrade DIR [--out NEW]`: rewrite an old dataset in the current format, no release.

Datasets written before row-group checksums (e.g. `tests/data/old_newton_short`) read silently wrong
when a byte flips (21 of 30 flips, issue 33), and their MCAP twins each start their clock at 0,
so two shards opened together in Foxglove lie on top of each other (issue 35). A release fixes
both but renumbers, splits and adds a card; `upgrade` keeps the dataset what it is: the same
episodes (ids, rows, every column), manifest provenance, rules, episode metadata, events and
side files, in shards with row-group CRC-32s and a footer CRC, MCAP on the one timeline.

Safety, in order: the input must pass `validate` (an upgrade must never bless corrupted bytes
with fresh checksums); no writer may hold it (its folder lock is held throughout) and no other
build may write the output (`store.publish.claim_output`); the new folder is built beside the
output, its rows compared with the input's column by column, validated, and only then swapped
in (`store.publish.publish_folder`: an in-place upgrade exchanges the two folders, so a crash
leaves the old dataset or the new one, never neither). Anything wrong is one line, exit 2.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from dlo_data.errors import DloDataError
from dlo_data.store.upgrade import WHAT, rewrite_shards, same_rows

if TYPE_CHECKING:

    from dlo_data.validate import Report



@dataclass
class UpgradeResult:
    """What `upgrade_dataset` did."""

    source: Path
    out: Path
    episodes: int
    shards: int
    was_current: bool  # the input already carried checksums (it was rewritten all the same)
    notes: list[str]
    idle_values_normalised: int = 0  # idle hands' diagnostics stored as NaN, now zeros / null


def _refuse(message: str, path: Path) -> DloDataError:
    return DloDataError(f"{message}; nothing written", file=str(path))


def _check_arguments(src: Path, out: Path) -> None:
    """Bad arguments, before anything is locked or read."""
    from dlo_data.store.layout import MANIFEST
    from dlo_data.store.manifest import is_release_folder

    if src.is_file():
        raise _refuse("is a file, not a dataset folder", src)
    if not src.is_dir():
        raise _refuse("dataset folder does not exist", src)
    if not os.path.lexists(src / MANIFEST):
        raise _refuse(f"not a dataset folder (no {MANIFEST})", src)
    if is_release_folder(src):
        raise _refuse("a release: build it again with `dlo-data release` (upgrade rewrites "
                      "plain datasets, a release's card, splits and checksum list would be lost)",
                      src)
    if out.resolve() == src.resolve():
        return
    if out.resolve().is_relative_to(src.resolve()):
        raise _refuse("--out lies inside the dataset it upgrades", out)
    if out.is_file() or (out.exists() and any(out.iterdir())):
        raise _refuse("--out exists and is not an empty folder; choose a new folder", out)


def _first_error(report: Report, root: Path, what: str) -> DloDataError | None:
    errors = report.errors
    if not errors:
        return None
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return _refuse(f"{what} fails validate: {errors[0]}{more}; run dlo-data validate {root}",
                   root)


def _side_files(src: Path) -> list[Path]:
    """Files of `src` that are neither its manifest, nor shards, nor lock or temporaries:
    copied as they are (a README, `profiles/`, `recipes/`, `meta/`, ...)."""
    from dlo_data.store.layout import MANIFEST, MCAP_DIR, PARQUET_DIR, TMP_PREFIX, WRITER_LOCK

    keep = []
    for p in sorted(src.rglob("*")):
        rel = p.relative_to(src)
        if not p.is_file() or p.is_symlink() or rel.parts[0] in (PARQUET_DIR, MCAP_DIR):
            continue
        if rel.as_posix() in (MANIFEST, WRITER_LOCK) or p.name.startswith(TMP_PREFIX):
            continue
        keep.append(rel)
    return keep


@contextmanager
def _naming_the_output(work: Path, dest: Path, needed: int) -> Iterator[None]:
    """A storage error of the writer names its folder, the work folder that is removed at
    once: name the output instead, and about how much it needs."""
    from dlo_data.store.oserrors import StorageError, _mb

    try:
        yield
    except StorageError as exc:
        if exc.file is None or not Path(exc.file).is_relative_to(work):
            raise
        raise StorageError(f"{exc.reason} (writing the upgraded copy beside it, about "
                           f"{_mb(needed)} needed)", file=str(dest),
                           errno_name=exc.errno_name) from exc


def _note_normalised(work: Path, normalised: int) -> None:
    """Say in the manifest's `upgraded` event which values the current convention changed."""
    from dlo_data.store.manifest import load_manifest

    m = load_manifest(work)
    m.events["upgraded"]["details"][-1]["idle_hand_values_normalised"] = normalised
    m.save(work)


@contextmanager
def _input_lock(src: Path, dest: Path) -> Iterator[None]:
    """The input's writer lock for the whole upgrade (no writer adds episodes meanwhile). An
    input on a read-only disk cannot take it, and needs none (nothing can write there): with
    --out it is upgraded all the same; in place it is refused by the lock's own line."""
    import errno

    from dlo_data.store.lock import FolderLock

    lock = FolderLock(src)
    try:
        lock.acquire()
    except DloDataError as exc:
        cause = exc.__cause__
        if dest == src or not (isinstance(cause, OSError)
                               and cause.errno in (errno.EROFS, errno.EACCES, errno.EPERM)):
            raise
    try:
        yield
    finally:
        lock.release()  # a no-op when it was not taken


def upgrade_dataset(src: str | Path, out: str | Path | None = None, *,
                    jobs: int = 1) -> UpgradeResult:
    """Rewrite dataset `src` in the current format at `out` (default: in place); see the
    module docstring. Raises `DloDataError` (one line) and leaves no output on any failure."""
    from dlo_data.store.atomic import work_dir_for
    from dlo_data.store.manifest import load_manifest
    from dlo_data.store.oserrors import one_line_os_errors
    from dlo_data.store.publish import claim_output, publish_folder
    from dlo_data.validate import validate_dataset

    src = Path(src)
    dest = Path(out) if out is not None else src
    _check_arguments(src, dest)
    with one_line_os_errors(file=dest), _input_lock(src, dest), claim_output(dest) as notes:
        report = validate_dataset(src, jobs=jobs)
        err = _first_error(report, src, "the dataset")
        if err is not None:
            raise err
        m = load_manifest(src)
        was_current = all(s.footer_crc32 is not None for s in m.shards)
        needed = sum(f.bytes for s in m.shards for f in (s.parquet, s.mcap) if f is not None)
        work = work_dir_for(dest)
        shutil.rmtree(work, ignore_errors=True)
        try:
            with _naming_the_output(work, dest, needed), \
                    one_line_os_errors(file=dest, needed_bytes=needed):
                n = rewrite_shards(src, work, m)
                new = load_manifest(work)
                normalised = 0
                for a, b in zip(m.shards, new.shards):
                    why, n_norm = same_rows(src / a.parquet.path, work / b.parquet.path)
                    if why:
                        raise _refuse(f"rewriting {a.parquet.path} would change its data: {why}"
                                      " (please report this)", src)
                    normalised += n_norm
                if normalised:
                    _note_normalised(work, normalised)
                for rel in _side_files(src):
                    (work / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src / rel, work / rel)
                err = _first_error(validate_dataset(work, jobs=jobs), dest, "the upgraded copy")
                if err is not None:
                    raise err
                publish_folder(work, dest)
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise
    return UpgradeResult(src, dest, m.n_episodes, n, was_current, list(notes), normalised)


def upgrade(
    path: Path = typer.Argument(..., help="Dataset folder to upgrade (holds manifest.json)."),
    out: Path | None = typer.Option(
        None, "--out", help="Write the upgraded dataset here (a new or empty folder) and leave "
                            "PATH as it is; default: replace PATH (atomically)."),
    jobs: int | None = typer.Option(
        None, "--jobs", "-j", min=1,
        help="Shards validated in parallel processes; default: one per CPU core (at most 8)."),
) -> None:
    """Rewrite an old dataset in the current format (checksums, one MCAP timeline).

    Row-group CRC-32s, a footer CRC and MCAP twins on one timeline;
    the same episodes and values, no release. The input must pass
    validate; the result is validated before it replaces PATH (or is
    written to --out)."""
    from dlo_data.jobs import resolve_jobs

    r = upgrade_dataset(path, out, jobs=resolve_jobs(jobs))
    for note in r.notes:
        typer.echo(note)
    where = str(r.out) if r.out != r.source else f"{r.out} (in place)"
    typer.echo(f"upgraded {r.source} -> {where}: {r.episodes:,} episodes in {r.shards} "
               f"shard(s), {WHAT}; validate passes"
               + (" (it already had checksums: rewritten all the same)" if r.was_current
                  else ""))
    if r.idle_values_normalised:
        typer.echo(f"note: {r.idle_values_normalised:,} diagnostic values of idle hands were NaN "
                   "(the old convention) and are now what the schema says ((0, 0, 0) for a "
                   "position, null for an error); states, actions and every other value are "
                   "unchanged")


def register(app: typer.Typer) -> None:
    app.command("upgrade")(upgrade)
