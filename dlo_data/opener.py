"""`dlo_data.open_dataset(path_or_url, fetch=...)`: the one way in, above the store, that picks
where a dataset's blocks come from.

As mcap's `make_reader` picks a reader for a stream, this picks the store reader's
`BlockSource` (`dlo_data.store.sources`): a folder is read from its shard files, whole shards
decoded on first read (`LocalShards`, default) or with `fetch="row_group"` one row group per
episode read, the last few kept (`RowGroupShards`, what the data service uses). A URL
(http(s)://, s3://, gs://, file://, any fsspec URL) goes through `dlo_data.remote`: mirrored
whole into the cache first (default, every shard verified against the manifest's sha256) and
then read like a folder, or fetched lazily on first read by a `RemoteShards` source
(`fetch="shard"` or `fetch="row_group"`). Keeping the choice here is what lets the store
import nothing above it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, get_args

from dlo_data.store.reader import Dataset
from dlo_data.store.sources import RowGroupShards
from dlo_data.urls import is_url

Fetch = Literal["mirror", "shard", "row_group"]


def open_dataset(
    path_or_url: str | Path, *, verify: str = "fast", cache_dir: str | Path | None = None,
    fetch: Fetch = "mirror", max_groups: int = 32,
) -> Dataset:
    """Open a dataset folder written by dlo-data, or a dataset URL (any fsspec URL).

    `verify` ("fast" default, "full", "none") and the row-group checks on every decode are the
    store's: see `dlo_data.store.reader.open_dataset`.

    A URL is, with `fetch="mirror"` (default), mirrored into `cache_dir` first, each shard
    verified against the manifest's sha256, then read like a folder; `fetch="shard"` or
    `"row_group"` opens it lazily instead (`dlo_data.remote.open_remote_dataset`; its source,
    `ds.source`, can `prefetch()` every shard). A folder is read whole shard by whole shard,
    except with `fetch="row_group"`: then an episode read decodes only its row group. Either
    way the data are the same; `max_groups` bounds the row groups kept decoded.
    """
    if fetch not in get_args(Fetch):
        raise ValueError(f"fetch must be one of {', '.join(get_args(Fetch))}, not {fetch!r}")
    if not is_url(path_or_url):
        source = RowGroupShards(path_or_url, keep=max_groups) if fetch == "row_group" else None
        return Dataset(path_or_url, verify=verify, source=source)
    if fetch == "mirror":
        from dlo_data.remote import resolve_dataset_path

        return Dataset(resolve_dataset_path(str(path_or_url), cache_dir), verify=verify)
    from dlo_data.remote import open_remote_dataset

    return open_remote_dataset(str(path_or_url), cache_dir, fetch=fetch, max_groups=max_groups)
