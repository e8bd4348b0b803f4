"""A user ingests a ROS 2 (MCAP) bag of RealSense topics, read without ROS."""

from __future__ import annotations

import numpy as np
import pytest
from _ingest_helpers import ordering_invariant_error, rendered_episode, write_rosbag

from dlo_data.ingest import IngestError, ingest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset


@pytest.mark.parametrize(("bgr", "float_depth", "compressed"),
                         [(False, False, False), (True, True, False), (False, False, True)])
def test_bag_becomes_an_episode(tmp_path, bgr, float_depth, compressed):
    ep = rendered_episode()
    bag = write_rosbag(tmp_path / "bags" / "run_0", ep, bgr=bgr, float_depth=float_depth,
                       compressed=compressed)
    assert (bag / "metadata.yaml").is_file() and list(bag.glob("*.mcap"))
    summary = ingest(tmp_path / "bags", tmp_path / "ds")
    assert summary.format == "rosbag"
    assert (summary.episodes, summary.transitions, summary.frames) == (1, 3, 4)
    assert validate_dataset(tmp_path / "ds").ok
    got = open_dataset(tmp_path / "ds").episode(0)
    for k in range(4):  # the motion frames between rest frames were not taken
        assert ordering_invariant_error(got.states[k], ep.states[k]) < 0.005
    np.testing.assert_allclose(got.timestamps, [1.0, 3.0, 5.0, 7.0])
    np.testing.assert_allclose(got.delta[0, 0], [0.01, -0.005], atol=1e-7)


def test_bag_without_depth_topic(tmp_path):
    bag = write_rosbag(tmp_path / "run_0", rendered_episode(), depth_topic=False)
    with pytest.raises(IngestError, match=r"run_0: no depth topic \(\*/aligned_depth_to_color"):
        ingest(bag, tmp_path / "ds", fmt="rosbag", strict=True)


def test_not_a_bag(tmp_path):
    bag = tmp_path / "run_0"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    summary = ingest(bag, tmp_path / "ds", fmt="rosbag")
    assert summary.episodes == 0 and "cannot open ROS 2 bag" in summary.skipped[0][1]
