"""Perception inside ingest (issue 22, point 4): one bad frame costs that frame, not its
recording, and a good frame stranded between rejected ones is counted, not silently dropped."""

from __future__ import annotations

import numpy as np
import pytest
from _ingest_helpers import rendered_episode, write_rgbd_episode

from dlo_data.ingest import ingest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset

pytest.importorskip("cv2")
pytest.importorskip("skimage")


def _fold(points: np.ndarray) -> np.ndarray:
    """The state with its last 15 points folded back onto the rope: a hairpin at one end."""
    out = points.copy()
    out[-15:] = points[-16::-1][:15]
    return out


def test_a_folded_state_costs_its_frame_not_its_recording(tmp_path, monkeypatch):
    from dlo_data.perception import pipeline

    ep = rendered_episode(n_frames=6)
    folder = write_rgbd_episode(tmp_path / "ep", ep)
    real = pipeline.Perceiver.perceive

    def fold_frame_1(self, color, depth, camera=None, previous=None, **kw):
        res = real(self, color, depth, camera, previous, **kw)
        if kw.get("frame") == 1:  # marked ok, yet neighbours sit on top of each other
            res = pipeline.PerceptionResult(_fold(res.points), res.quality, res.mask,
                                            res.centreline_px, res.flipped)
        return res

    monkeypatch.setattr(pipeline.Perceiver, "perceive", fold_frame_1)
    summary = ingest(folder, tmp_path / "ds", fmt="rgbd")
    assert summary.recordings_ok == 1, summary.to_dict()
    assert summary.rejected == {"perception_fail": 1, "isolated_frame": 1}
    reasons = [str(r) for r in summary.rejections]
    assert any("frame 1" in r and "spacing" in r for r in reasons), reasons
    assert any("frame 0" in r and "without a neighbour" in r for r in reasons), reasons
    assert (summary.episodes, summary.transitions) == (1, 3)  # frames 2-5 kept
    assert validate_dataset(tmp_path / "ds").ok
    got = open_dataset(tmp_path / "ds").episode(0)
    assert got.states.shape == (4, 70, 3)
