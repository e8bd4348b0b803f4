"""Bounded caches: the column cache clean-up (size limit by env var) and the reader's shard LRU."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from loader_fixtures import make_records, write_dataset

from dlo_data.errors import DloDataError
from dlo_data.store.reader import open_dataset
from dlo_data.store.sources import ShardCache, reader_cache_bytes
from dlo_data.torch_data import TransitionDataset
from dlo_data.torch_data.columns import (
    COLUMN_CACHE_ENV,
    column_cache_limit,
    prune_column_caches,
)


def _dataset(root: Path, seed: int, n: int = 6) -> Path:
    write_dataset(root, make_records(n, 9, seed=seed))
    return root


def test_old_column_caches_are_removed_beyond_the_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    (cache / "remote").mkdir(parents=True)  # not a column cache: never touched
    (cache / "remote" / "x.parquet").write_bytes(b"x" * 10)
    a = TransitionDataset(_dataset(tmp_path / "a", 0), cache_dir=cache)
    a.columns()
    one = sum(p.stat().st_size for p in a.store.cache_path.rglob("*") if p.is_file())
    old = time.time() - 100
    os.utime(a.store.cache_path / "complete", (old, old))  # a used long ago
    # room for one cache only: building b's removes a's, never b's own
    monkeypatch.setenv(COLUMN_CACHE_ENV, str(1.5 * one / (1 << 30)))
    b = TransitionDataset(_dataset(tmp_path / "b", 1), cache_dir=cache)
    b.columns()
    assert not a.store.cache_path.exists()
    assert (b.store.cache_path / "complete").exists()
    assert (cache / "remote" / "x.parquet").exists()
    # an open dataset keeps its mapping; a fresh open of a rebuilds and reads the same rows
    again = TransitionDataset(tmp_path / "a", cache_dir=cache)
    np.testing.assert_array_equal(again[0:5]["state"].numpy(),
                                  TransitionDataset(tmp_path / "a", storage="memory")[0:5][
                                      "state"].numpy())


def test_prune_keeps_the_cache_in_use_and_drops_stale_temporaries(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    ds = TransitionDataset(_dataset(tmp_path / "a", 0), cache_dir=cache)
    ds.columns()
    stale = cache / ".tmp-deadbeef-x"
    stale.mkdir()
    fresh = cache / ".tmp-cafe-y"
    fresh.mkdir()
    old = time.time() - 7200
    os.utime(stale, (old, old))
    removed = prune_column_caches(cache, keep=ds.store.key, max_bytes=0)
    assert removed == [stale]
    assert ds.store.cache_path.exists() and fresh.exists()
    removed = prune_column_caches(cache, max_bytes=0)
    assert removed == [ds.store.cache_path]


def test_cache_limit_env_is_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(COLUMN_CACHE_ENV, "0.5")
    assert column_cache_limit() == 1 << 29
    monkeypatch.setenv(COLUMN_CACHE_ENV, "lots")
    with pytest.raises(DloDataError, match=COLUMN_CACHE_ENV):
        column_cache_limit()
    monkeypatch.setenv("DLO_DATA_READER_CACHE_MB", "x")
    with pytest.raises(DloDataError, match="DLO_DATA_READER_CACHE_MB"):
        reader_cache_bytes()


def test_reader_keeps_a_bounded_number_of_decoded_shards(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "ds"
    write_dataset(root, make_records(12, 9, seed=2), target_shard_bytes=20_000)
    monkeypatch.setenv("DLO_DATA_READER_CACHE_MB", "0")  # keep only the shard in use
    ds = open_dataset(root)
    assert len(ds.manifest.shards) >= 3
    first = ds.episode(int(ds.episode_ids[0]))
    states0 = np.array(first.states)
    for ep in ds.episodes():
        assert ep.states.shape == (10, 70, 3)
        assert len(ds.source.shards) == 1
    # arrays handed out before eviction stay valid
    np.testing.assert_array_equal(first.states, states0)
    # with the default budget every (small) shard stays decoded
    monkeypatch.delenv("DLO_DATA_READER_CACHE_MB")
    ds = open_dataset(root)
    list(ds.episodes())
    assert len(ds.source.shards) == len(ds.manifest.shards)


def test_shard_cache_drops_least_recently_used() -> None:
    class _T:
        def __init__(self, n: int) -> None:
            self.nbytes = n

    class _B:
        def __init__(self, n: int) -> None:
            self.table = _T(n)

    c = ShardCache(250)
    c.put(0, [_B(100)])  # type: ignore[list-item]
    c.put(1, [_B(100)])  # type: ignore[list-item]
    assert c.get(0) is not None  # 0 is now the most recent
    c.put(2, [_B(100)])  # type: ignore[list-item]
    assert 1 not in c and 0 in c and 2 in c and c.bytes == 200
    c.put(3, [_B(1000)])  # type: ignore[list-item]  # larger than the budget: kept alone
    assert 3 in c and len(c) == 1


def test_cache_built_shard_by_shard_equals_the_decoded_arrays(tmp_path: Path) -> None:
    """The build unmaps each shard's written pages (bounded RSS); the files keep every row."""
    root = tmp_path / "ds"
    write_dataset(root, make_records(12, 9, seed=4), target_shard_bytes=20_000)
    mapped = TransitionDataset(root, cache_dir=tmp_path / "cache").store.arrays()
    memory = TransitionDataset(root, storage="memory").store.arrays()
    assert set(mapped) == set(memory)
    for k in memory:
        np.testing.assert_array_equal(mapped[k], memory[k])
