"""One writer per dataset folder: an OS lock held for the writer's whole life.

Two writers on one folder each rewrite the manifest from their own view, so one's episodes
vanish from the commit record (two `ingest --out SAME` lost 100 of 200 episodes, both exiting
0). `flock` on a lock file in the folder makes the second writer refuse at once, naming the
holder (pid, host, command, start time, written into the lock file). The kernel drops a flock
when the holder's process ends however it ends, kill -9 included, so a lock is never stale: a
resumed writer after a crash simply gets it. The file itself stays (removing a lock file that
another process may have just opened would let two writers in); only its contents are cleared.

flock is advisory and per host: it stops dlo-data writers, not other programs, and it is not
reliable on some network file systems (NFS before Linux 2.6.12, some FUSE mounts).
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import socket
import sys
from pathlib import Path

from dlo_data.errors import DloDataError
from dlo_data.store.layout import WRITER_LOCK

_HELD: set[int] = set()  # lock fds of this process, closed in forked children (see below)


def _close_in_child() -> None:
    # A forked child (a multiprocessing worker) shares the parent's lock; closing its copy of
    # the fd keeps the lock with the parent alone, so it ends when the parent does.
    for fd in list(_HELD):
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()


os.register_at_fork(after_in_child=_close_in_child)


class _FlockFile:
    """An exclusive, non-blocking flock on a lock file that is removed on release.

    The file is removed while still locked: a process that opened it just before then finds,
    once it holds its flock, that the name now points elsewhere (or nowhere), and tries again
    on the current file, so the removal never lets two holders in. A killed holder leaves the
    file (the kernel drops its flock); the next holder takes it over and removes it.
    Subclasses name the file and word the refusals.
    """

    path: Path
    _fd: int | None

    def _where(self) -> Path:  # the folder the refusals name
        raise NotImplementedError

    def _busy(self, holder: str) -> str:
        raise NotImplementedError

    def acquire(self) -> _FlockFile:
        for _ in range(100):  # a new file each time a holder removed the one opened
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                raise DloDataError(f"cannot create the lock {self.path.name} ({exc.strerror})",
                                   file=str(self._where())) from exc
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _describe(fd)
                os.close(fd)
                raise DloDataError(self._busy(holder), file=str(self._where())) from None
            except OSError as exc:
                os.close(fd)
                raise DloDataError(f"cannot lock {self._where().name} ({exc.strerror})",
                                   file=str(self._where())) from exc
            if _same_file(fd, self.path):
                _record_holder(fd)
                self._fd = fd
                _HELD.add(fd)
                return self
            os.close(fd)
        raise DloDataError(f"cannot lock {self._where().name}: its lock file keeps being "
                           "replaced", file=str(self._where()))

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        _HELD.discard(fd)
        try:
            try:
                os.unlink(self.path)  # still locked: see the class docstring
            except OSError:
                pass  # a leftover lock file is harmless: the next holder takes it over
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def __enter__(self) -> _FlockFile:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class FolderLock(_FlockFile):
    """The one writer of a dataset folder: a flock on `<root>/.writer.lock`, which `release()`
    removes (a finished dataset keeps no empty lock file); process exit drops the flock."""

    def __init__(self, root: Path) -> None:
        self.path = root / WRITER_LOCK
        self._fd: int | None = None

    def _where(self) -> Path:
        return self.path.parent

    def _busy(self, holder: str) -> str:
        return (f"another writer is using this dataset folder ({holder}); wait for it to "
                "finish or write elsewhere (one writer per folder)")


class OutputLock(_FlockFile):
    """A flock on `<parent>/.<name>.lock`, beside an output folder that a release or an export
    builds elsewhere and then swaps in (store/publish.py).

    The lock cannot live inside the output: the folder it is in is exchanged at publish. It is
    held from the check that the output may be written to the publish, so two builds of one
    output never both pass the check and the later silently replace the earlier.
    """

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = out.with_name(f".{out.name}.lock")
        self._fd: int | None = None

    def _where(self) -> Path:
        return self.out

    def _busy(self, holder: str) -> str:
        return (f"another release or export is writing this output ({holder}); wait for it "
                "to finish or choose another output folder")


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _record_holder(fd: int) -> None:
    """Who holds the lock, for the refusal another process prints."""
    info = {"pid": os.getpid(), "host": socket.gethostname(),
            "command": " ".join([os.path.basename(sys.argv[0] or "python"), *sys.argv[1:]]),
            "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
    except OSError:
        pass  # a full disk: the lock holds all the same, a refusal says "not yet recorded"


def _describe(fd: int) -> str:
    """The holder as its lock file tells it (it may be mid-write: then say so)."""
    try:
        raw = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        info = json.loads(raw)
        cmd = " ".join(str(info.get("command", "?")).split())  # one line, whatever argv held
        cmd = cmd if len(cmd) <= 120 else cmd[:117] + "..."
        return (f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started "
                f"{info.get('started', '?')}: {cmd}")
    except (OSError, ValueError, AttributeError):
        return "holder not yet recorded"
