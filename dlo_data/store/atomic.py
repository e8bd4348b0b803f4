"""Crash-safe file commits: write under a temporary name, fsync, rename, fsync the folder."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from dlo_data.store.layout import TMP_PREFIX


def tmp_path_for(final: Path) -> Path:
    return final.with_name(f"{TMP_PREFIX}{os.getpid()}-{final.name}")


def fsync_path(path: Path) -> None:
    """fsync a file's data or a folder's entries (a rename is durable once its folder is)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit_file(tmp: Path, final: Path) -> None:
    """Make a finished temporary file visible under its final name, durably."""
    fsync_path(tmp)
    os.replace(tmp, final)
    fsync_path(final.parent)


def write_bytes_atomic(final: Path, data: bytes) -> None:
    tmp = tmp_path_for(final)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, final)
    fsync_path(final.parent)


def publish_dir(work: Path, out: Path) -> None:
    """Swap a finished folder built under a temporary name into place (an old one is removed)."""
    import shutil

    if out.exists():
        shutil.rmtree(out)
    os.replace(work, out)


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
