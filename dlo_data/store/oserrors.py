"""Operating-system errors (a full disk, an I/O error, a permission) as one line.

An adversarial run failed write/fsync/rename/unlink with ENOSPC or EIO in 71 places and got 71
tracebacks. Every writing path now turns an `OSError` into a `StorageError`: one line naming
the file, the errno's name and its text, and for a full disk how much space is free there and,
where the caller knows it, about how much the output needs. The CLI prints it and exits 2.
"""

from __future__ import annotations

import errno
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from dlo_data.errors import DloDataError


class StorageError(DloDataError):
    """A file could not be written or read because of the storage, not the data."""

    def __init__(self, message: str, *, file: str | None = None, errno_name: str = "") -> None:
        super().__init__(message, file=file)
        self.errno_name = errno_name


def _mb(n: int) -> str:
    return f"{n / 1e6:,.1f} MB" if n >= 100_000 else f"{n:,} bytes"


def _free_bytes(where: str | None) -> int | None:
    if not where:
        return None
    for p in (Path(where), *Path(where).parents):
        try:
            return shutil.disk_usage(p).free
        except OSError:
            continue
    return None


def storage_error(exc: OSError, *, file: str | Path | None = None,
                  needed_bytes: int | None = None) -> StorageError:
    """The one-line form of `exc`; `file` names the output when the error names no file."""
    name = (errno.errorcode.get(exc.errno, f"errno {exc.errno}") if exc.errno is not None
            else "")
    where = exc.filename if exc.filename is not None else file
    where = str(where) if where is not None else None
    text = exc.strerror or str(exc) or type(exc).__name__
    msg = f"{name}: {text}" if name else text
    if exc.filename2 is not None:
        msg += f" (renaming to {exc.filename2})"
    if exc.errno == errno.ENOSPC:
        free = _free_bytes(where)
        if free is not None:
            msg += f"; {_mb(free)} free there"
        if needed_bytes:
            msg += f", about {_mb(needed_bytes)} needed"
    return StorageError(msg, file=where, errno_name=name)


@contextmanager
def one_line_os_errors(file: str | Path | None = None,
                       needed_bytes: int | None = None) -> Iterator[None]:
    """Raise any `OSError` of the block as a `StorageError` (see `storage_error`)."""
    try:
        yield
    except OSError as exc:
        raise storage_error(exc, file=file, needed_bytes=needed_bytes) from exc
