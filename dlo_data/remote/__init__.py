"""Remote datasets: any fsspec URL (http(s)://, s3://, gs://, file://) read through a local cache.

`resolve_dataset_path(url)` mirrors a dataset (manifest first, then every Parquet shard, each
verified against the manifest's sha256, retried when broken, renamed into place only when whole)
and returns a local folder that `open_dataset` and the torch datasets read like any other.
`open_remote_dataset(url)` fetches lazily instead, on first read: whole shards, or with
`fetch="row_group"` just the episode's Parquet row group by byte range. Plain paths pass
through untouched. Served datasets (`dlo-data serve`) are at `http://HOST:PORT/d/<dataset id>`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from dlo_data.remote.errors import (
    ChecksumMismatchError,
    DownloadError,
    RemoteError,
    RemoteNotFoundError,
)
from dlo_data.remote.fetch import RetryPolicy
from dlo_data.urls import is_url

if TYPE_CHECKING:  # pragma: no cover
    from dlo_data.remote.dataset import LazyFetch
    from dlo_data.store.reader import Dataset

__all__ = [
    "ChecksumMismatchError",
    "DownloadError",
    "RemoteError",
    "RemoteNotFoundError",
    "RetryPolicy",
    "is_url",
    "open_remote_dataset",
    "resolve_dataset_path",
]

def resolve_dataset_path(
    path_or_url: str | Path,
    cache_dir: str | Path | None = None,
    *,
    token: str | None = None,
    storage_options: dict[str, Any] | None = None,
    with_mcap: bool = False,
    workers: int = 4,
    policy: RetryPolicy = RetryPolicy(),
) -> Path:
    """A local dataset folder for a path or URL; URLs are mirrored (verified) into the cache.

    `cache_dir` defaults to `$DLO_DATA_CACHE/remote` or `~/.cache/dlo-data/remote`; `token` (or
    `$DLO_DATA_TOKEN`) is sent as a bearer token to http(s) servers; `storage_options` go to
    fsspec (e.g. s3 credentials). Already-verified shards are not downloaded again. Offline,
    a complete earlier mirror is returned with a warning.
    """
    if not is_url(path_or_url):
        return Path(path_or_url)
    from dlo_data.remote.mirror import Mirror

    m = Mirror(str(path_or_url), cache_dir, token=token, storage_options=storage_options,
               policy=policy, with_mcap=with_mcap)
    m.sync_manifest()
    return m.fetch_all(workers=workers)


def open_remote_dataset(
    url: str,
    cache_dir: str | Path | None = None,
    *,
    token: str | None = None,
    storage_options: dict[str, Any] | None = None,
    policy: RetryPolicy = RetryPolicy(),
    fetch: LazyFetch = "shard",
    max_groups: int = 32,
) -> Dataset:
    """Open a URL with data fetched on first read (one manifest download up front).

    The store's reader over a `RemoteShards` source (`ds.source`; `ds.source.prefetch()`
    downloads every shard now). `fetch="shard"`: whole shards, sha256-verified, cached;
    `fetch="row_group"`: only the episode's row group by byte range (structural checks, the
    last `max_groups` decoded groups kept), for browsing large datasets.
    """
    from dlo_data.remote.dataset import RemoteShards
    from dlo_data.remote.mirror import Mirror
    from dlo_data.store.reader import Dataset

    mirror = Mirror(url, cache_dir, token=token, storage_options=storage_options, policy=policy)
    source = RemoteShards(mirror, fetch=fetch, max_groups=max_groups)  # checks `fetch` first
    mirror.sync_manifest()
    # Shards are verified by sha256 as they arrive, which is stronger than verify="full".
    return Dataset(mirror.root, verify="none", source=source)
