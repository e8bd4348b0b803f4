"""A local, verified mirror of one remote dataset: the manifest first, shards on demand.

Layout of a mirror (itself a valid dataset folder that `open_dataset` and `validate` accept):

    <cache>/<name>-<hash of url>/manifest.json          the remote manifest (see `with_mcap`)
                                 data/shard-*.parquet   fetched shards, each sha256-verified
                                 meta/remote.json       source URL and the verified checksums
                                 meta/remote-manifest.json   the remote manifest, verbatim
                                 meta/partial/*.part    downloads cut short, kept to resume

MCAP shards are for inspection, not training, so by default they are not fetched and the local
manifest names none (a Parquet-only dataset, as `DatasetWriter(write_mcap=False)` makes); the
remote manifest is kept verbatim beside it. A lock file next to the mirror keeps DataLoader
workers of one machine from downloading the same shard twice.

A download cut short (network down, process killed) leaves its bytes in `meta/partial/`, named
by the file's sha256 in the manifest, so the next run, in this process or another, asks only
for the rest; the whole file is checked against that sha256 before it is used. Partials of
files the current manifest no longer names are deleted with the stale shards.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from dlo_data.errors import DatasetCorruptError
from dlo_data.remote.errors import DownloadError, RemoteError
from dlo_data.remote.fetch import RetryPolicy, fetch_verified, read_small
from dlo_data.remote.paths import check_dataset_path
from dlo_data.store.atomic import remove_stale_tmp, write_bytes_atomic
from dlo_data.store.jsonread import loads_bounded
from dlo_data.store.layout import MANIFEST, MCAP_DIR, PARQUET_DIR
from dlo_data.store.manifest import FileEntry, Manifest

log = logging.getLogger(__name__)

CACHE_ENV = "DLO_DATA_CACHE"
TOKEN_ENV = "DLO_DATA_TOKEN"
REMOTE_META = "meta/remote.json"
REMOTE_MANIFEST = "meta/remote-manifest.json"
PARTIAL_DIR = "meta/partial"
_thread_lock = threading.Lock()


def default_cache_dir() -> Path:
    """`$DLO_DATA_CACHE/remote`, else `~/.cache/dlo-data/remote` (beside the column caches)."""
    env = os.environ.get(CACHE_ENV)
    base = Path(env).expanduser() if env else Path.home() / ".cache" / "dlo-data"
    return base / "remote"


def mirror_name(url: str) -> str:
    """A readable, collision-free folder name for a URL: last path part + url hash."""
    tail = re.sub(r"[^A-Za-z0-9._-]+", "_", url.rstrip("/").rsplit("/", 1)[-1])[:48] or "dataset"
    return f"{tail}-{hashlib.sha256(url.rstrip('/').encode()).hexdigest()[:12]}"


def _storage_options(url: str, token: str | None, extra: dict[str, Any] | None) -> dict[str, Any]:
    opts = dict(extra or {})
    token = token if token is not None else os.environ.get(TOKEN_ENV)
    if token and url.startswith(("http://", "https://")):
        ck = dict(opts.get("client_kwargs", {}))
        headers = dict(ck.get("headers", {}))
        headers.setdefault("Authorization", f"Bearer {token}")
        ck["headers"] = headers
        opts["client_kwargs"] = ck
    return opts


class Mirror:
    """Fetch-and-verify access to one remote dataset, cached under `cache_dir`."""

    def __init__(
        self,
        url: str,
        cache_dir: str | Path | None = None,
        *,
        token: str | None = None,
        storage_options: dict[str, Any] | None = None,
        policy: RetryPolicy = RetryPolicy(),
        with_mcap: bool = False,
    ) -> None:
        import fsspec

        self.url = url.rstrip("/")
        self.policy = policy
        self.with_mcap = with_mcap
        try:
            self.fs, self.base = fsspec.core.url_to_fs(
                self.url, **_storage_options(self.url, token, storage_options))
        except (ImportError, ValueError) as exc:
            raise RemoteError(f"cannot open this URL with fsspec ({exc}); http(s) needs "
                              "aiohttp, s3 needs s3fs, gs needs gcsfs", file=self.url) from exc
        self.root = Path(cache_dir or default_cache_dir()).expanduser() / mirror_name(self.url)
        self._lock_path = self.root.with_name(self.root.name + ".lock")
        self.manifest: Manifest | None = None

    # -- helpers ----------------------------------------------------------------------------
    def _remote(self, rel: str) -> tuple[str, str]:
        return f"{self.base.rstrip('/')}/{rel}", f"{self.url}/{rel}"

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Threads of this process and other processes on this machine take turns."""
        self._lock_path.parent.mkdir(parents=True, exist_ok=True)
        with _thread_lock, open(self._lock_path, "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def _verified(self) -> dict[str, str]:
        p = self.root / REMOTE_META
        try:
            doc = json.loads(p.read_text())
        except (OSError, ValueError):
            return {}
        return dict(doc.get("verified", {})) if doc.get("url") == self.url else {}

    def _save_verified(self, verified: dict[str, str]) -> None:
        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        doc = {"url": self.url, "verified": verified}
        write_bytes_atomic(self.root / REMOTE_META, json.dumps(doc, indent=1).encode())

    def is_cached(self, entry: FileEntry) -> bool:
        """Whether a verified copy of this file is in the mirror already."""
        return self._is_current(entry, self._verified())

    def remote(self, rel: str) -> tuple[str, str]:
        """(filesystem path, URL) of a file of the remote dataset."""
        return self._remote(rel)

    def partial_path(self, entry: FileEntry) -> Path:
        """Where the bytes of an unfinished download of this file version are kept."""
        tag = hashlib.sha256(entry.path.encode()).hexdigest()[:8]
        return self.root / PARTIAL_DIR / f"{entry.sha256[:32]}-{tag}.part"

    def _is_current(self, entry: FileEntry, verified: dict[str, str]) -> bool:
        p = self.root / entry.path
        return (verified.get(entry.path) == entry.sha256 and p.is_file()
                and p.stat().st_size == entry.bytes)

    # -- manifest ---------------------------------------------------------------------------
    def sync_manifest(self) -> Manifest:
        """Fetch the remote manifest and make it the mirror's; offline, keep the cached one."""
        path, url = self._remote(MANIFEST)
        try:
            raw = read_small(self.fs, path, url=url, policy=self.policy)
        except DownloadError as exc:
            local = self.root / REMOTE_MANIFEST
            if "access refused" in exc.reason or not local.is_file():
                raise
            log.warning("%s; using the cached manifest of %s", exc, self.root)
            raw = local.read_bytes()
        # bounded as every manifest read is (store/jsonread.py): a 100,000-deep document is
        # one error line, not a RecursionError
        doc = loads_bounded(raw, file=url, what="remote manifest")
        if not isinstance(doc, dict):
            raise DatasetCorruptError("remote manifest is not a JSON object", file=url)
        manifest = Manifest.from_dict(doc, file=url)
        for s in manifest.shards:
            for e in (s.parquet, s.mcap):
                if e is not None:
                    check_dataset_path(e.path, file=url)
        if not self.with_mcap:
            for s in doc.get("shards", []):
                s["mcap"] = None
        with self._locked():
            (self.root / "meta").mkdir(parents=True, exist_ok=True)
            remove_stale_tmp(self.root)  # of killed downloads; live ones hold this lock
            write_bytes_atomic(self.root / REMOTE_MANIFEST, raw)
            local_doc = json.dumps(doc, indent=1).encode()
            if not (self.root / MANIFEST).is_file() or (
                    (self.root / MANIFEST).read_bytes() != local_doc):
                write_bytes_atomic(self.root / MANIFEST, local_doc)
            self._prune(manifest)
        self.manifest = manifest
        return manifest

    def _wanted(self, manifest: Manifest) -> list[FileEntry]:
        out = [s.parquet for s in manifest.shards]
        if self.with_mcap:
            out += [s.mcap for s in manifest.shards if s.mcap is not None]
        return out

    def _prune(self, manifest: Manifest) -> None:
        """Drop cached shards the (new) manifest no longer names, so the mirror stays valid."""
        wanted = self._wanted(manifest)
        keep = {e.path for e in wanted}
        keep_partial = {self.partial_path(e).name for e in wanted}
        partials = self.root / PARTIAL_DIR
        if partials.is_dir():
            for p in partials.iterdir():
                if p.is_file() and p.name not in keep_partial:
                    p.unlink()
        for sub in (PARQUET_DIR, MCAP_DIR):
            d = self.root / sub
            if not d.is_dir():
                continue
            for p in d.rglob("*"):
                if p.is_file() and p.relative_to(self.root).as_posix() not in keep:
                    p.unlink()

    # -- shards -----------------------------------------------------------------------------
    def fetch(self, entry: FileEntry) -> Path:
        """The local, verified copy of one shard, downloading it if missing or stale."""
        if self._is_current(entry, self._verified()):
            return self.root / entry.path
        with self._locked():
            verified = self._verified()
            if not self._is_current(entry, verified):
                remote_path, url = self._remote(entry.path)
                fetch_verified(self.fs, remote_path, self.root / entry.path, size=entry.bytes,
                               sha256=entry.sha256, url=url, policy=self.policy,
                               partial=self.partial_path(entry))
                verified = self._verified()
                verified[entry.path] = entry.sha256
                self._save_verified(verified)
        return self.root / entry.path

    def fetch_all(self, *, workers: int = 4) -> Path:
        """Mirror every shard (parallel downloads); return the mirror folder."""
        manifest = self.manifest or self.sync_manifest()
        with self._locked():
            verified = self._verified()
            todo = [e for e in self._wanted(manifest) if not self._is_current(e, verified)]
            if not todo:
                return self.root
            if workers <= 1 or len(todo) == 1:
                try:
                    for e in todo:
                        self._fetch_unlocked(e)
                        verified[e.path] = e.sha256
                finally:
                    self._save_verified(verified)
                return self.root
            pool = ThreadPoolExecutor(max_workers=max(1, workers))
            futures = {pool.submit(self._fetch_unlocked, e): e for e in todo}
            failure: BaseException | None = None
            try:
                for fut in as_completed(futures):
                    exc = fut.exception()
                    if exc is None:
                        verified[futures[fut].path] = futures[fut].sha256
                    elif failure is None:
                        failure = exc
                        pool.shutdown(wait=False, cancel_futures=True)
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
                self._save_verified(verified)  # what did arrive whole is kept
            if failure is not None:
                raise failure
        return self.root

    def _fetch_unlocked(self, entry: FileEntry) -> Path:
        remote_path, url = self._remote(entry.path)
        return fetch_verified(self.fs, remote_path, self.root / entry.path, size=entry.bytes,
                              sha256=entry.sha256, url=url, policy=self.policy,
                              partial=self.partial_path(entry))
