"""`dlo_data.open_dataset(path_or_url)`: the one way in, above the store, that picks a source.

As mcap's `make_reader` picks a reader for a stream, this picks where a dataset's blocks come
from: a folder is read by the store (`dlo_data.store.reader.Dataset`, which knows only local
folders); a URL (http(s)://, s3://, gs://, file://, any fsspec URL) goes through
`dlo_data.remote`, either mirrored whole into the cache first (default, every shard verified
against the manifest's sha256) or fetched lazily on first read (`fetch="shard"` or
`fetch="row_group"`). Keeping the choice here is what lets the store import nothing above it.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

from dlo_data.store.reader import Dataset
from dlo_data.urls import is_url

if TYPE_CHECKING:  # pragma: no cover
    from dlo_data.remote.dataset import RemoteDataset

Fetch = Literal["mirror", "shard", "row_group"]


def open_dataset(
    path_or_url: str | Path, *, verify: str = "fast", cache_dir: str | Path | None = None,
    fetch: Fetch = "mirror",
) -> Dataset | RemoteDataset:
    """Open a dataset folder written by dlo-data, or a dataset URL (any fsspec URL).

    `verify` ("fast" default, "full", "none") and the row-group checks on every decode are the
    store's: see `dlo_data.store.reader.open_dataset`.

    A URL is, with `fetch="mirror"` (default), mirrored into `cache_dir` first, each shard
    verified against the manifest's sha256, then read like a folder; `fetch="shard"` or
    `"row_group"` opens it lazily instead (`dlo_data.remote.open_remote_dataset`). For a
    folder `fetch` changes nothing: local shards are always decoded on first read.
    """
    if not is_url(path_or_url):
        return Dataset(path_or_url, verify=verify)
    if fetch == "mirror":
        from dlo_data.remote import resolve_dataset_path

        return Dataset(resolve_dataset_path(str(path_or_url), cache_dir), verify=verify)
    if fetch not in ("shard", "row_group"):
        raise ValueError("fetch must be 'mirror', 'shard' or 'row_group'")
    from dlo_data.remote import open_remote_dataset

    return open_remote_dataset(str(path_or_url), cache_dir, fetch=fetch)
