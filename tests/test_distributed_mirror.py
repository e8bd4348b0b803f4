"""The driver's fsspec mirror: shards first, manifest last; the URL copy is a valid dataset."""

from __future__ import annotations

import numpy as np

from dlo_data import DatasetWriter, open_dataset
from dlo_data.distributed.mirror import FsspecMirror, is_url
from dlo_data.distributed.units import ROUNDS_PER_UNIT, default_unit_size, make_units
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset


def test_units_are_contiguous_and_cover_everything():
    units = make_units([5, 1, 2, 9, 3], 2)
    assert [u.episodes for u in units] == [(1, 2), (3, 5), (9,)]
    assert [u.unit_id for u in units] == [0, 1, 2]


def test_default_unit_is_several_rounds_of_worlds_but_at_most_an_actors_share():
    # plenty of work: several rounds of W, so worlds refill and a unit has one tail, not many
    assert default_unit_size(100_000, 256, 4) == ROUNDS_PER_UNIT * 256
    # little work: no actor gets more than its share, so all of them are busy
    assert default_unit_size(512, 256, 1) == 512
    assert default_unit_size(512, 256, 2) == 256
    assert default_unit_size(10, 256, 4) == 3
    assert default_unit_size(1, 8, 16) == 1


def test_mirror_to_file_url_commit_by_commit(tmp_path):
    local, remote = tmp_path / "local", tmp_path / "remote"
    url = f"file://{remote}"
    assert is_url(url) and not is_url(str(local))
    mirror = FsspecMirror(local, url)
    with DatasetWriter(local, source={"kind": "test"}) as w:
        for e in range(3):
            w.add(random_episode(e, t=4))
        w.commit()
        assert mirror.sync() == 3  # parquet + mcap + manifest
        assert validate_dataset(remote).ok
        for e in range(3, 5):
            w.add(random_episode(e, t=4))
    mirror.sync()
    assert mirror.sync() == 1  # only the manifest is re-sent when nothing changed
    ds = open_dataset(remote)
    assert ds.n_episodes == 5 and validate_dataset(remote).ok
    np.testing.assert_array_equal(ds.episode(4).states, random_episode(4, t=4).states)


def test_resume_pulls_the_remote_manifest(tmp_path):
    local, remote = tmp_path / "local", tmp_path / "remote"
    url = f"file://{remote}"
    with DatasetWriter(local, source={"kind": "test"}) as w:
        w.add(random_episode(0, t=4))
    FsspecMirror(local, url).sync()
    staging = tmp_path / "staging"
    m2 = FsspecMirror(staging, url)
    assert m2.pull_manifest()
    with DatasetWriter(staging, resume=True) as w:
        assert w.committed_episode_ids == {0}
        w.add(random_episode(1, t=4))
    m2.sync()
    ds = open_dataset(remote)
    assert sorted(ds.episode_ids.tolist()) == [0, 1] and validate_dataset(remote).ok
