"""The torch column cache is sized and filled from one manifest snapshot (issue 33, item 7): a
writer committing between `TransitionDataset()` and its first access gave `ValueError: could
not broadcast ... (7,70,3) into shape (0,70,3)`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from loader_fixtures import make_records

from dlo_data import DatasetWriter
from dlo_data.errors import DatasetCorruptError
from dlo_data.torch_data import TransitionDataset


def _write(root: Path, records: list, resume: bool = False) -> None:
    with DatasetWriter(root, source={"kind": "test"}, resume=resume) as w:
        for r in records:
            w.add(r)


@pytest.mark.parametrize("storage", ["mmap", "memory"])
def test_a_commit_between_open_and_first_access_is_not_read(tmp_path: Path,
                                                            storage: str) -> None:
    root = tmp_path / "ds"
    records = make_records(6, 9, seed=5)
    _write(root, records[:3])
    ds = TransitionDataset(root, storage=storage, cache_dir=tmp_path / "cache")
    n = len(ds)
    _write(root, records[3:], resume=True)  # committed after sizing, before the fill
    arrays = ds.store.arrays()
    assert len(ds) == n and arrays["states"].shape[0] == ds.store.n_rows
    assert set(np.unique(arrays["meta"][:, 0]).tolist()) == {r.episode_id for r in records[:3]}
    item = ds[n - 1]  # the last transition of the snapshot reads whole
    assert all(np.isfinite(np.asarray(v)).all() for v in item.values())
    again = TransitionDataset(root, storage=storage, cache_dir=tmp_path / "cache")
    assert len(again) > n  # a new open sees the new episodes


def test_a_shard_replaced_after_open_is_refused_at_fill(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    records = make_records(4, 9, seed=6)
    _write(root, records[:2])
    ds = TransitionDataset(root, storage="memory")
    with DatasetWriter(root, source={"kind": "test"}, overwrite=True) as w:
        for r in records[2:]:
            w.add(r)
    with pytest.raises(DatasetCorruptError, match="replaced or removed since the dataset was "
                                                  "opened"):
        ds.store.arrays()
