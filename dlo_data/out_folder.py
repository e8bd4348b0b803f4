"""The one output-folder rule of the commands that create a dataset (generate, ingest).

`--out` must be a new folder, an empty one, or an existing dataset together with `--resume`
(or `--overwrite` where a command has it). Anything else is refused in one line before any
input is read, any model is built or anything is created: a dataset written among a user's own
files fails `validate` forever (one `file_extra` per user file), and a URL handed to a command
that writes only local folders became a folder literally named `s3:` in the working directory.

The check is cheap (a few stat calls) and runs first; the writer's own checks stay, since a
folder can change between the two.
"""

from __future__ import annotations

from pathlib import Path

from dlo_data.errors import DloDataError
from dlo_data.outputs import check_output_folder
from dlo_data.store.layout import MANIFEST, MCAP_DIR, PARQUET_DIR, TMP_PREFIX, WRITER_LOCK
from dlo_data.urls import is_url

# What a writer leaves in a folder before its first commit (or when killed while creating it):
# such a folder is still "empty" for the rule, so a rerun after a crash is never blocked.
_WRITER_LEFTOVERS = {WRITER_LOCK}
_WRITER_DIRS = {PARQUET_DIR, MCAP_DIR}


def refuse_url(out: str, flag: str = "--out", *, supported: str = "") -> None:
    """One line for a URL given to a command (or mode) that writes only local folders."""
    if is_url(out):
        where = f"; {supported}" if supported else ""
        raise DloDataError(f"{flag} {out}: this command writes a local folder, not a URL{where}")


def foreign_entries(folder: Path) -> list[str]:
    """Names in `folder` that no dataset writer put there (sorted); empty for a fresh folder."""
    names = []
    for p in folder.iterdir():
        if p.name in _WRITER_LEFTOVERS or p.name.startswith(TMP_PREFIX):
            continue
        if p.name in _WRITER_DIRS and p.is_dir() and not p.is_symlink() and not any(
                p.iterdir()):
            continue
        names.append(p.name)
    return sorted(names)


def check_dataset_out(out: str | Path, *, resume: bool = False, overwrite: bool = False,
                      flag: str = "--out", again: str = "--resume") -> bool:
    """Refuse an `--out` that breaks the rule; True when it holds a dataset already.

    `again` names the option that continues an existing dataset (for the message).
    """
    if isinstance(out, str):
        if not out.strip():
            raise DloDataError(f"{flag} is empty: name the folder to write")
        refuse_url(out, flag)
    out = Path(out)
    check_output_folder(out, flag)
    if not out.exists():
        return False
    manifest = out / MANIFEST
    if manifest.is_file():
        if not (resume or overwrite):
            raise DloDataError(f"{flag} {out}: a dataset already exists here; pass {again} to "
                               "continue it, or choose a new folder")
        return True
    try:
        foreign = foreign_entries(out)
    except OSError as exc:
        raise DloDataError(f"{flag} {out}: cannot list the folder ({exc.strerror})") from exc
    if foreign:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3
                                           else "")
        raise DloDataError(f"{flag} {out}: the folder exists and is not a dataset (it holds "
                           f"{shown}); name a new or empty folder")
    return False


def check_no_live_writer(out: Path) -> None:
    """Name a writer that holds `out` now, in the first second rather than after the models
    load (the writer's own lock still decides; this only makes the refusal early)."""
    from dlo_data.store.lock import FolderLock

    if (out / WRITER_LOCK).is_file():
        FolderLock(out).acquire().release()


def remove_unused_dataset(out: Path, *, created: bool) -> bool:
    """Remove what a writer made in a folder that was new or empty before the run, when the run
    ended before committing any episode: an empty dataset is not a result, and it would block
    the rerun. Only the writer's own files go; anything else found there stays, and so does
    the folder unless this run `created` it. True when nothing of the run is left."""
    from dlo_data.store.manifest import load_manifest

    if not out.is_dir():
        return False
    manifest = out / MANIFEST
    if manifest.is_file():
        try:
            if load_manifest(out).episodes.id:
                return False  # committed episodes are never removed
        except DloDataError:
            return False  # not ours to judge: leave it for validate
        manifest.unlink()
    for name in (WRITER_LOCK,):
        (out / name).unlink(missing_ok=True)
    for p in out.iterdir():
        if p.name.startswith(TMP_PREFIX) and p.is_file():
            p.unlink()
    for sub in _WRITER_DIRS:
        d = out / sub
        if d.is_dir() and not d.is_symlink():
            for p in d.iterdir():
                if p.is_file() and (p.name.startswith("shard-") or p.name.startswith(
                        TMP_PREFIX)):
                    p.unlink()
            if not any(d.iterdir()):
                d.rmdir()
    if any(out.iterdir()):
        return False
    if created:
        out.rmdir()
    return True


def check_replaceable_out(out: Path, *, overwrite: bool, is_ours: bool, what: str,
                          flag: str = "--out") -> None:
    """The rule for commands that build a whole folder and may replace an earlier one of theirs
    (release, export): a new or empty folder, or with --overwrite exactly such an earlier
    folder. A folder of something else is refused without suggesting --overwrite (which the
    builder would then refuse too)."""
    check_output_folder(out, flag)
    if not out.is_dir() or not any(out.iterdir()):
        return
    if is_ours:
        if not overwrite:
            raise DloDataError(f"{flag} {out}: an earlier {what} is here; pass --overwrite to "
                               "replace it, or name a new folder")
        return
    shown = ", ".join(sorted(p.name for p in out.iterdir())[:3])
    raise DloDataError(f"{flag} {out}: the folder exists and is not a {what} (it holds "
                       f"{shown}); name a new or empty folder")
