"""A `Dataset` over a remote URL that fetches each shard the first time it is read.

Opening costs one manifest download; `episode(i)` then downloads (and sha256-verifies) only the
shard that holds episode i. Everything else is the local reader, unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dlo_data.remote.fetch import RetryPolicy
from dlo_data.remote.mirror import Mirror
from dlo_data.store.reader import Dataset


class RemoteDataset(Dataset):
    """`open_dataset` semantics for a URL, with shards fetched lazily into the cache."""

    def __init__(
        self,
        url: str,
        cache_dir: str | Path | None = None,
        *,
        token: str | None = None,
        storage_options: dict[str, Any] | None = None,
        policy: RetryPolicy = RetryPolicy(),
    ) -> None:
        self.mirror = Mirror(url, cache_dir, token=token, storage_options=storage_options,
                             policy=policy)
        self.mirror.sync_manifest()
        # Shards are verified by sha256 as they arrive, which is stronger than verify="full".
        super().__init__(self.mirror.root, verify="none")
        self.url = self.mirror.url

    def shard_path(self, shard_id: int) -> Path:
        return self.mirror.fetch(self._shards[shard_id].parquet)

    def prefetch(self, workers: int = 4) -> None:
        """Download every shard now (e.g. before a training run goes offline)."""
        self.mirror.fetch_all(workers=workers)

    def __repr__(self) -> str:
        return (f"RemoteDataset({self.url!r}, episodes={self.n_episodes}, "
                f"transitions={self.n_transitions}, cache={str(self.root)!r})")
