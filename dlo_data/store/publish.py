"""Publishing a folder built elsewhere (a release, an export) under its final name, never losing
both the old and the new one, and one build per output at a time.

The old way removed the old folder, then renamed the new one in: an EIO on that rename left
neither, a SIGKILL in the removal left half an old release (shards, no manifest) that `verify`
and `release --overwrite` then refused. Now the new folder is renamed in *before* the old one
is removed:

- On Linux, `renameat2(RENAME_EXCHANGE)` swaps the two names in one atomic step; the work
  folder's name then holds the old output, removed afterwards (a kill before that leaves it as
  a dead build's work folder, which the next build removes: `atomic.remove_dead_work_dirs`).
- Elsewhere (or on a file system without it) the old folder is renamed aside first, under a
  name that records host and pid (`aside_dir_for`), the new one renamed in, the old one
  removed. A failed rename-in puts the old one back at once; a kill between the two renames
  leaves no output but the aside folder, which the next build of that output renames back
  (`recover_interrupted_publish`) before it looks at anything.

`claim_output` holds an `OutputLock` from the caller's check that the output may be written to
the publish, so two builds without `--overwrite` cannot both find the output free.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import shutil
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from dlo_data.store.atomic import _alive, fsync_path, host_siblings, remove_dead_work_dirs
from dlo_data.store.lock import OutputLock

ASIDE_PREFIX = ".old-"  # the old output during a rename-aside swap: .old-HOST-PID-NAME
_AT_FDCWD = -100
_RENAME_EXCHANGE = 1 << 1
_NOT_SUPPORTED = {errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV}


def _renameat2():  # noqa: ANN202 - a ctypes function or None
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.renameat2  # glibc 2.28+
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


_RENAMEAT2 = _renameat2()


def exchange(a: Path, b: Path) -> bool:
    """Swap the names `a` and `b` atomically; False when this system or file system cannot
    (then nothing changed), an OSError naming `b` when the swap itself failed."""
    if _RENAMEAT2 is None:
        return False
    rc = _RENAMEAT2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in _NOT_SUPPORTED:
        return False
    raise OSError(err, os.strerror(err), str(b))


def aside_dir_for(out: Path) -> Path:
    """Where the old output waits during a rename-aside swap (host and pid: see module doc)."""
    return out.with_name(f"{ASIDE_PREFIX}{socket.gethostname()}-{os.getpid()}-{out.name}")


def _stale_asides(out: Path) -> list[Path]:
    """Aside folders of `out` left by dead builds on this host, or by an earlier publish of
    this process whose removal failed (the caller holds the output lock: none of this
    process's swaps of `out` is under way), newest first."""
    found = [p for p, pid in host_siblings(out, ASIDE_PREFIX)
             if pid == os.getpid() or not _alive(pid)]
    return sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)


def recover_interrupted_publish(out: Path) -> list[str]:
    """Finish what a build killed mid-swap left (this host's builds only): with no output,
    the old one waiting aside is renamed back; with an output, the aside one is the replaced
    old output and is removed. Returns what was done, one line each."""
    done = []
    for aside in _stale_asides(out):
        if not os.path.lexists(out):
            os.rename(aside, out)
            fsync_path(out.parent)
            done.append(f"{out}: restored from {aside.name}, left by a build killed while "
                        "replacing it")
        else:
            shutil.rmtree(aside, ignore_errors=True)
            done.append(f"{out}: removed {aside.name}, the old output a killed build replaced")
    return done


def publish_folder(work: Path, out: Path) -> None:
    """Give the finished folder `work` the name `out`, replacing an old `out` (module doc)."""
    if not os.path.lexists(out):
        os.rename(work, out)
        fsync_path(out.parent)
        return
    if exchange(work, out):
        fsync_path(out.parent)
        shutil.rmtree(work, ignore_errors=True)  # now the old output; a leftover is a dead
        return  # build's work folder to the next build
    aside = aside_dir_for(out)
    if os.path.lexists(aside):  # an earlier publish's old output this process could not remove
        shutil.rmtree(aside)
    os.rename(out, aside)
    try:
        os.rename(work, out)
    except BaseException:
        try:
            os.rename(aside, out)  # the old one back; if even that fails, the next build does
        except OSError:
            pass
        raise
    fsync_path(out.parent)
    shutil.rmtree(aside, ignore_errors=True)


def _missing_folders(path: Path) -> list[Path]:
    missing = []
    for p in (path, *path.parents):
        if p.exists():
            break
        missing.append(p)
    return missing


@contextmanager
def claim_output(out: Path) -> Iterator[list[str]]:
    """Hold `out`'s output lock for the block, after finishing a killed build's swap and
    removing dead builds' work folders; yields what the recovery did. On an error, the parent
    folders this created (if still empty) are removed with the lock file."""
    made = _missing_folders(out.parent)
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = OutputLock(out).acquire()
    try:
        notes = recover_interrupted_publish(out)
        remove_dead_work_dirs(out)  # a killed build's ~2 GB of parts and half-built shards
        yield notes
    except BaseException:
        lock.release()
        for p in made:  # deepest first
            try:
                p.rmdir()
            except OSError:
                break
        raise
    lock.release()
