"""Size checks made before anything is decoded, so a hostile file is a bad recording, not a crash.

A 4 KB npz can declare a (10^6, 10^6) array, an HDF5 dataset a petabyte, a zip member a
gigabyte it does not hold, and a PNG 12000 x 12000 pixels: loading any of them first and checking
later raises MemoryError (which used to abort the whole run) or takes gigabytes. Every reader
checks the declared size here first: npy headers through `numpy.lib.format` (no data read), zip
members through their declared `file_size`, HDF5 datasets through shape and dtype, images through
Pillow's header-only `Image.open`. Limits are far above any real rope recording.

Files are opened only when they are regular files (`open_regular`): a `tuple_000.npz` symlink to
/dev/zero was read without end (OOM-killed at 36 s), and a FIFO named like a frame blocked ingest
forever. Symlinks are followed and the file they name is what is checked.
"""

from __future__ import annotations

import os
import stat
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from dlo_data.ingest.errors import IngestError

MAX_IMAGE_PIXELS = 40_000_000  # 8K UHD is 33 Mpx; a 12000 x 12000 image (144 Mpx) is refused
MAX_NPZ_MEMBER_BYTES = 64 << 20  # one array of one tuple file (a state is 1.7 KB)
MAX_ARRAY_BYTES = 256 << 20  # a side array read whole (actions, rest frames, one frame's image)
MAX_NPY_HEADER = 10_000
MAX_TEXT_BYTES = 256 << 20  # a JSON / JSONL / text side file (actions, camera, time stamps)
_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISDIR, "a folder"))


def _mb(n: float) -> str:
    return f"{n / 2**20:,.0f} MiB" if n < 2**40 else f"{n / 2**40:,.0f} TiB"


def _not_regular(path: str | Path, mode: int, frame: int | None) -> IngestError:
    kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
    real = os.path.realpath(path)
    via = f" (a symlink to {real})" if real != os.path.abspath(path) else ""
    return IngestError(f"is {kind}{via}, not a regular file: recordings are read from plain "
                       "files only", file=str(path), frame=frame, reason="not_a_file")


def check_regular(path: str | Path, *, frame: int | None = None,
                  max_bytes: int | None = None) -> os.stat_result:
    """The stat of `path` (symlinks followed) if it is a regular file of at most `max_bytes`.

    Raises IngestError(not_a_file / too_large); FileNotFoundError passes through unchanged, so
    callers keep their own word for a missing file. Nothing is opened: a FIFO does not block.
    """
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise _not_regular(path, st.st_mode, frame)
    if max_bytes is not None and st.st_size > max_bytes:
        raise IngestError(f"file is {_mb(st.st_size)} (limit {_mb(max_bytes)}): not a rope "
                          "recording's file, refused before reading", file=str(path),
                          frame=frame, reason="too_large")
    return st


def open_regular(path: str | Path, *, frame: int | None = None,
                 max_bytes: int | None = None) -> BinaryIO:
    """`path` opened for binary reading, only if it is a regular file (checked before opening,
    and again on the open descriptor, so a swap in between is caught too)."""
    check_regular(path, frame=frame, max_bytes=max_bytes)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise _not_regular(path, st.st_mode, frame)
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | Path, *, max_bytes: int = MAX_TEXT_BYTES,
                 frame: int | None = None) -> bytes:
    """The bytes of a regular file of at most `max_bytes` (IngestError otherwise)."""
    with open_regular(path, frame=frame, max_bytes=max_bytes) as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:  # it grew after the check
        raise IngestError(f"file grew past {_mb(max_bytes)} while read", file=str(path),
                          frame=frame, reason="too_large")
    return data


def read_text(path: str | Path, *, max_bytes: int = MAX_TEXT_BYTES) -> str:
    """A regular text file of at most `max_bytes`, as UTF-8 (IngestError if it is not)."""
    try:
        return read_regular(path, max_bytes=max_bytes).decode("utf-8")
    except UnicodeDecodeError as e:
        raise IngestError(f"not UTF-8 text ({e.reason} at byte {e.start})", file=str(path),
                          reason="unreadable") from None


def load_npz(path: Path, names: Iterable[str] | None = None,
             max_bytes: int = MAX_NPZ_MEMBER_BYTES) -> dict[str, np.ndarray]:
    """The arrays `names` (all when None) of an .npz, each size-checked before it is read.

    Members not asked for are never decompressed. Raises IngestError (reason `unreadable` or
    `too_large`) naming the file and the member.
    """
    try:
        fp = open_regular(path)
    except FileNotFoundError:
        raise IngestError("no such file", file=str(path), reason="unreadable") from None
    except OSError as e:
        raise IngestError(f"cannot open npz: {e.strerror or e}", file=str(path),
                          reason="unreadable") from None
    with fp:
        return _load_npz(fp, path, names, max_bytes)


def _load_npz(fp: BinaryIO, path: Path, names: Iterable[str] | None,
              max_bytes: int) -> dict[str, np.ndarray]:
    try:
        zf = zipfile.ZipFile(fp)
    except (OSError, zipfile.BadZipFile, ValueError, EOFError) as e:
        raise IngestError(f"cannot read npz: {e}", file=str(path), reason="unreadable") from None
    out: dict[str, np.ndarray] = {}
    with zf:
        members = {i.filename[:-4]: i for i in zf.infolist() if i.filename.endswith(".npy")}
        wanted = members if names is None else {n: members[n] for n in names if n in members}
        for name, info in wanted.items():
            where = f"{path}[{name}]"
            if info.file_size > max_bytes:
                raise IngestError(
                    f"member {name!r} declares {_mb(info.file_size)} uncompressed (limit "
                    f"{_mb(max_bytes)}): not a rope recording, refused before decompressing",
                    file=str(path), reason="too_large")
            try:
                with zf.open(info) as fp:
                    version = np.lib.format.read_magic(fp)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(
                            fp, max_header_size=MAX_NPY_HEADER)
                    else:
                        shape, _, dtype = np.lib.format.read_array_header_2_0(
                            fp, max_header_size=MAX_NPY_HEADER)
                declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if declared > max_bytes or declared > info.file_size:
                    raise IngestError(
                        f"member {name!r} declares shape {tuple(shape)} {dtype} "
                        f"({_mb(declared)}) but holds {info.file_size} bytes: refused before "
                        "loading", file=str(path), reason="too_large")
                with zf.open(info) as fp:
                    out[name] = np.lib.format.read_array(fp, allow_pickle=False)
            except IngestError:
                raise
            except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
                raise IngestError(f"cannot read {where}: {e}", file=str(path),
                                  reason="unreadable") from None
    return out


def load_npz_names(path: Path) -> list[str]:
    """The array names an .npz holds (for messages), read from its directory only."""
    try:
        with open_regular(path) as fp, zipfile.ZipFile(fp) as zf:
            return [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
    except (OSError, IngestError, zipfile.BadZipFile, ValueError, EOFError):
        return []


def check_image_size(width: int, height: int, *, file: str, frame: int | None) -> None:
    if width * height > MAX_IMAGE_PIXELS:
        raise IngestError(
            f"image declares {width} x {height} pixels (> {MAX_IMAGE_PIXELS:,}): refused before "
            "decoding", file=file, frame=frame, reason="too_large")


def check_dataset(ds: Any, what: str, *, file: str, per_row: bool = False,
                  max_bytes: int = MAX_ARRAY_BYTES) -> None:
    """An HDF5 dataset (or one row of it, `per_row`) that fits `max_bytes`, from shape and dtype.

    A chunked dataset that declares rows but has no chunk written holds only its fill value:
    a 3.2 KB file declaring (10^6, 70, 3) cost 9.5 minutes of reading zeros. It is refused from
    its storage size, before any row is read."""
    shape = tuple(int(n) for n in ds.shape)
    if ds.chunks is not None and int(np.prod(shape, dtype=object)) > 0:
        try:
            stored = int(ds.id.get_storage_size())
        except (AttributeError, OSError, RuntimeError, ValueError):
            stored = -1
        if stored == 0:
            raise IngestError(
                f"{what} declares shape {shape} {ds.dtype} but stores no data (no chunk "
                "written: every value would be the fill value): refused before reading",
                file=file, reason="too_large")
    dims = shape[1:] if per_row else shape
    declared = int(np.prod(dims, dtype=object)) * int(np.dtype(ds.dtype).itemsize)
    if declared > max_bytes:
        scope = "one row of " if per_row else ""
        raise IngestError(
            f"{scope}{what} declares shape {shape} {ds.dtype} ({_mb(declared)}; limit "
            f"{_mb(max_bytes)}): refused before reading", file=file, reason="too_large")
