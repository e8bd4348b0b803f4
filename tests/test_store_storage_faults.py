"""Storage faults in a dataset writer's commit (issue 33, item 6): every failed os.write /
fsync / replace / unlink call is one line naming the file and the errno, what was committed
before stays readable, no temporary stays, and a resumed writer finishes the dataset."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest
from _faults import CODES, FUNCTIONS, count, inject

from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DloDataError
from dlo_data.store.layout import TMP_PREFIX
from dlo_data.store.oserrors import StorageError
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset


def _first_shard(root: Path) -> None:
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(3):
            w.add(random_episode(e, t=4, seed=1))


def _second_shard(root: Path) -> None:
    with DatasetWriter(root, source={"kind": "test"}, resume=True) as w:
        for e in range(3, 5):
            w.add(random_episode(e, t=4, seed=1))


def test_every_storage_fault_in_a_commit_is_one_line_and_loses_nothing(tmp_path: Path
                                                                      ) -> None:
    probe = tmp_path / "probe"
    _first_shard(probe)
    calls = count(lambda: _second_shard(probe))
    assert calls["fsync"] >= 4 and calls["replace"] >= 3 and calls["write"] >= 1
    storage_errors = 0
    for name in FUNCTIONS:
        for at in range(1, calls[name] + 1):
            root = tmp_path / f"{name}-{at}"
            _first_shard(root)
            code = CODES[at % 2]
            with inject(name, at, code):
                try:
                    _second_shard(root)
                except DloDataError as exc:
                    assert "\n" not in str(exc)
                    if isinstance(exc, StorageError):
                        assert errno.errorcode[code] in str(exc) and str(root) in str(exc)
                        storage_errors += 1
            ids = set(open_dataset(root).episode_ids.tolist())
            assert {0, 1, 2} <= ids <= {0, 1, 2, 3, 4}, (name, at)  # committed: all there
            assert not list(root.rglob(f"{TMP_PREFIX}*")), (name, at)
            if ids != {0, 1, 2, 3, 4}:
                _second_shard(root)  # resumed: the rest, once
            assert set(open_dataset(root).episode_ids.tolist()) == {0, 1, 2, 3, 4}
            assert validate_dataset(root).ok, (name, at, validate_dataset(root).errors[:2])
    assert storage_errors >= calls["fsync"] + calls["write"]


def test_a_writer_whose_manifest_commit_failed_refuses_to_go_on(tmp_path: Path) -> None:
    """Its manifest in memory may hold a shard the one on disk lacks: going on could commit
    episodes twice. It says so and points at resume."""
    root = tmp_path / "ds"
    _first_shard(root)
    w = DatasetWriter(root, source={"kind": "test"}, resume=True)
    w.add(random_episode(7, t=4, seed=1))
    with inject("replace", 3, errno.EIO) as fault:  # parquet, mcap, then the manifest
        with pytest.raises(StorageError, match="manifest.json: EIO"):
            w.commit()
    assert fault.fired
    with pytest.raises(DloDataError, match="failed to commit earlier.*resume"):
        w.commit()
    with pytest.raises(DloDataError, match="failed to commit earlier"):
        w.close()  # gives up the lock all the same
    assert set(open_dataset(root).episode_ids.tolist()) == {0, 1, 2}
    assert validate_dataset(root).ok  # the uncommitted shard's files are gone too
    _second_shard(root)
    assert set(open_dataset(root).episode_ids.tolist()) == {0, 1, 2, 3, 4}
