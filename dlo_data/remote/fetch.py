"""Fetch one file from any fsspec filesystem into a local path, verified and crash-safe.

Bytes arrive in ranged chunks (`cat_file(start, end)`), are hashed as they land in a partial
file, and the file is renamed into place only when its size and sha256 match the manifest: a
reader never sees a half-written or wrong shard. A transport error resumes from the bytes
already received, also in a later process when the caller names a lasting `partial` path (the
mirror keeps one per file version, named by its sha256); the resumed file is verified against
the manifest's sha256 at the end like any other, and a mismatch starts over from zero. A file
the server does not have (404) fails at once as "not found: URL", without retries.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dlo_data.remote.errors import ChecksumMismatchError, DownloadError, RemoteNotFoundError
from dlo_data.store.atomic import commit_file, tmp_path_for

log = logging.getLogger(__name__)

CHUNK_BYTES = 8 << 20


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently a download is retried."""

    attempts: int = 4
    backoff_s: float = 0.25  # doubled after each failed attempt
    chunk_bytes: int = CHUNK_BYTES


def _hash_prefix(path: Path) -> tuple[Any, int]:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
            n += len(block)
    return h, n


def fetch_verified(
    fs: Any,
    remote_path: str,
    dest: Path,
    *,
    size: int,
    sha256: str,
    url: str,
    policy: RetryPolicy = RetryPolicy(),
    on_chunk: Callable[[int], None] | None = None,
    partial: Path | None = None,
) -> Path:
    """Download `remote_path` to `dest`; `dest` appears only holding exactly (size, sha256).

    Raises `ChecksumMismatchError` when every attempt delivered wrong bytes,
    `RemoteNotFoundError` when there is no such file and `DownloadError` when the transport
    kept failing; `dest` is untouched in all cases. With `partial` (same filesystem as `dest`)
    the bytes received so far are kept there after a transport failure, for the next call.
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial if partial is not None else tmp_path_for(dest)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    if tmp.exists() and tmp.stat().st_size:
        log.info("%s: resuming from %d B already received", url, tmp.stat().st_size)
    last_exc: BaseException | None = None
    mismatch = False
    delay = policy.backoff_s
    for attempt in range(1, policy.attempts + 1):
        try:
            if tmp.exists() and not mismatch:
                h, offset = _hash_prefix(tmp)  # resume after a transport error
                if offset > size:
                    tmp.unlink()
                    h, offset = hashlib.sha256(), 0
            else:
                tmp.unlink(missing_ok=True)
                h, offset = hashlib.sha256(), 0
            mismatch = False
            with open(tmp, "ab") as out:
                while offset < size:
                    n = min(policy.chunk_bytes, size - offset)
                    data = fs.cat_file(remote_path, start=offset, end=offset + n)
                    if len(data) != n:
                        raise OSError(f"short read: {len(data)} B of {n} B at offset {offset}")
                    out.write(data)
                    h.update(data)
                    offset += n
                    if on_chunk is not None:
                        on_chunk(n)
            if h.hexdigest() != sha256:
                mismatch = True
                last_exc = ChecksumMismatchError(
                    f"sha256 of the downloaded bytes differs from the manifest (attempt "
                    f"{attempt} of {policy.attempts})", file=url)
                log.warning("%s", last_exc)
            else:
                commit_file(tmp, dest)
                return dest
        except Exception as exc:
            final = isinstance(exc, FileNotFoundError) or _is_auth_error(exc)
            if final and partial is None:  # a lasting partial stays a valid prefix
                tmp.unlink(missing_ok=True)
            if isinstance(exc, FileNotFoundError):
                raise RemoteNotFoundError(url, "the manifest names a file the server does not "
                                          "have") from exc
            if _is_auth_error(exc):
                raise DownloadError(f"access refused ({exc}); pass token= or set "
                                    "DLO_DATA_TOKEN", file=url) from exc
            transport = isinstance(exc, (OSError, ValueError, RuntimeError, TimeoutError)) or (
                type(exc).__module__.split(".")[0] in ("aiohttp", "botocore", "fsspec", "gcsfs",
                                                       "s3fs", "google"))
            if not transport:
                raise
            last_exc = exc
            log.warning("%s: download attempt %d of %d failed: %s", url, attempt,
                        policy.attempts, exc)
        if attempt < policy.attempts:
            time.sleep(delay)
            delay *= 2
    if partial is None or isinstance(last_exc, ChecksumMismatchError):
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
    if isinstance(last_exc, ChecksumMismatchError):
        raise ChecksumMismatchError(
            f"every one of {policy.attempts} downloads delivered bytes whose sha256 differs "
            "from the manifest; the cached copy was not written", file=url)
    raise DownloadError(
        f"download failed after {policy.attempts} attempts ({last_exc})", file=url
    ) from last_exc


def read_small(
    fs: Any, remote_path: str, *, url: str, policy: RetryPolicy = RetryPolicy()
) -> bytes:
    """Whole-file read with retries, for the manifest (its integrity is checked by parsing)."""
    delay = policy.backoff_s
    last_exc: BaseException | None = None
    for attempt in range(1, policy.attempts + 1):
        try:
            return bytes(fs.cat_file(remote_path))
        except FileNotFoundError as exc:
            raise RemoteNotFoundError(url, "is this a dlo-data dataset URL?") from exc
        except Exception as exc:
            if _is_auth_error(exc):
                raise DownloadError(f"access refused ({exc}); pass token= or set "
                                    "DLO_DATA_TOKEN", file=url) from exc
            last_exc = exc
            log.warning("%s: attempt %d of %d failed: %s", url, attempt, policy.attempts, exc)
        if attempt < policy.attempts:
            time.sleep(delay)
            delay *= 2
    raise DownloadError(f"unreachable after {policy.attempts} attempts ({last_exc})",
                        file=url) from last_exc


def fetch_range(fs: Any, remote_path: str, start: int, end: int, *, url: str,
                policy: RetryPolicy = RetryPolicy()) -> bytes:
    """Bytes [start, end) of a remote file, retried until exactly that many arrive."""
    delay = policy.backoff_s
    last_exc: BaseException | None = None
    for attempt in range(1, policy.attempts + 1):
        try:
            data = bytes(fs.cat_file(remote_path, start=start, end=end))
            if len(data) == end - start:
                return data
            last_exc = OSError(f"short read: {len(data)} B of {end - start} B at {start}")
        except Exception as exc:
            if isinstance(exc, FileNotFoundError):
                raise RemoteNotFoundError(url) from exc
            if _is_auth_error(exc):
                raise DownloadError(f"cannot read bytes {start}-{end} ({exc})", file=url) from exc
            last_exc = exc
        log.warning("%s: range attempt %d of %d failed: %s", url, attempt, policy.attempts,
                    last_exc)
        if attempt < policy.attempts:
            time.sleep(delay)
            delay *= 2
    raise DownloadError(f"bytes {start}-{end} unreadable after {policy.attempts} attempts "
                        f"({last_exc})", file=url) from last_exc


def _is_auth_error(exc: BaseException) -> bool:
    """401/403 from an HTTP server (aiohttp sets .status) or a filesystem's PermissionError."""
    return isinstance(exc, PermissionError) or getattr(exc, "status", None) in (401, 403)
