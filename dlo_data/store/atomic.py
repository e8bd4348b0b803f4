"""Crash-safe file commits: write under a temporary name, fsync, rename, fsync the folder."""

from __future__ import annotations

import hashlib
import os
import shutil
import socket
from pathlib import Path

from dlo_data.store.layout import TMP_PREFIX


def tmp_path_for(final: Path) -> Path:
    return final.with_name(f"{TMP_PREFIX}{os.getpid()}-{final.name}")


def work_dir_for(out: Path) -> Path:
    """The temporary sibling a whole folder (a release, an export) is built in before
    `store.publish.publish_folder` swaps it in: named by host and pid, so a later build can
    tell a killed builder's leftovers (`remove_dead_work_dirs`) from a live one's."""
    return out.with_name(f"{TMP_PREFIX}{socket.gethostname()}-{os.getpid()}-{out.name}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_dead_work_dirs(out: Path) -> list[Path]:
    """Delete the work folders of builds of `out` on this host whose process is gone.

    A SIGKILL (or SIGTERM, which skips Python's clean-up) during a release leaves its work
    folder behind, and at full size that holds ~2 GB of Arrow parts and half-built shards. Only
    folders named by `work_dir_for` for this host and a dead pid are removed: another host's
    build on a shared disk, or a live one here, is left alone.
    """
    removed: list[Path] = []
    for p, pid in host_siblings(out, TMP_PREFIX):
        if pid == os.getpid() or _alive(pid):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def host_siblings(out: Path, prefix: str) -> list[tuple[Path, int]]:
    """The siblings of `out` named `{prefix}{this host}-{pid}-{out.name}`, with their pid: the
    work and aside folders of builds of `out` on this host."""
    head = f"{prefix}{socket.gethostname()}-"
    found: list[tuple[Path, int]] = []
    if not out.parent.is_dir():
        return found
    for p in out.parent.iterdir():
        name = p.name
        if not (name.startswith(head) and name.endswith(f"-{out.name}")):
            continue
        pid = name[len(head):len(name) - len(out.name) - 1]
        if pid.isdigit():
            found.append((p, int(pid)))
    return found


def fsync_path(path: Path) -> None:
    """fsync a file's data or a folder's entries (a rename is durable once its folder is)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit_file(tmp: Path, final: Path) -> None:
    """Make a finished temporary file visible under its final name, durably; on an error the
    temporary is removed (the final name keeps what it had)."""
    try:
        fsync_path(tmp)
        os.replace(tmp, final)
    except BaseException:
        remove_quietly(tmp)
        raise
    fsync_path(final.parent)


def write_bytes_atomic(final: Path, data: bytes) -> None:
    """Replace `final` with `data` all at once; on any error the temporary is removed and the
    old file (if any) is left as it was."""
    tmp = tmp_path_for(final)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o666)
        try:
            view = memoryview(data)
            while view:  # os.write may write less than asked (and is what fault tests patch)
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
    except BaseException:
        remove_quietly(tmp)
        raise
    fsync_path(final.parent)


def remove_quietly(path: Path) -> None:
    """Delete a temporary on an error path; a failure to delete must not hide the error."""
    try:
        os.unlink(path)
    except OSError:
        pass


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def remove_stale_tmp(root: Path) -> list[Path]:
    """Delete temporaries a killed writer left behind; they never hold committed data."""
    removed = []
    for p in root.rglob(f"{TMP_PREFIX}*"):
        if p.is_file():
            p.unlink()
            removed.append(p)
    return removed
