"""`dlo-data ingest --ray`: several recordings read as Ray tasks give the single-process dataset."""

from __future__ import annotations

import numpy as np
import pytest
import ray
from _ingest_helpers import write_chain

from dlo_data import open_dataset
from dlo_data.distributed.ray_ingest import ray_executor
from dlo_data.ingest.pipeline import ingest
from dlo_data.validate import validate_dataset


@pytest.fixture(scope="module")
def ray_local():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_ingest_of_several_recordings_equals_single_process(ray_local, tmp_path):
    rng = np.random.default_rng(5)
    src = tmp_path / "rig"
    for i in range(4):
        write_chain(src / f"collect_{i:03d}", rng, 3 + i, rope="blue" if i % 2 else "white")
    one = ingest(src, tmp_path / "one", fmt="tuples")
    par = ingest(src, tmp_path / "ray", fmt="tuples", executor=ray_executor("local"))
    assert par.recordings_ok == one.recordings_ok == 4
    assert par.to_dict()["episodes"] == one.to_dict()["episodes"]
    assert validate_dataset(tmp_path / "ray").ok
    a, b = open_dataset(tmp_path / "one"), open_dataset(tmp_path / "ray")
    assert a.episode_ids.tolist() == b.episode_ids.tolist()
    for e in a.episode_ids.tolist():
        np.testing.assert_array_equal(a.episode(e).states, b.episode(e).states)
        np.testing.assert_array_equal(a.episode(e).delta, b.episode(e).delta)
        assert a.episode(e).rope_id == b.episode(e).rope_id
