"""The harder crossing set of issue 37 (robustness.crossing_frames) and what it must not move.

The set asks `random_rope` for an exact number of self-crossings (0-3), tags each crossing's
angle and distance from a rope end, and draws a third of its ropes at low contrast on strong
grain. The first robustness set, the renderer set and the sequences keep their frames: the
figures measured on them stay comparable (the scenes are drawn by the same random stream).
"""

from __future__ import annotations

import numpy as np
import pytest

from dlo_data.perception.robustness import (
    CROSSING_COUNTS,
    contrast,
    crossing_frames,
    robustness_frames,
    robustness_sequences,
)
from dlo_data.perception.synthetic import _segment_crossings, crossing_geometry, random_rope

pytest.importorskip("cv2")


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_random_rope_gives_the_crossings_asked_for(k):
    rng = np.random.default_rng(k)
    for _ in range(3):
        rope = random_rope(rng, crossings=k, lift=False)
        assert rope.crossings == k == len(_segment_crossings(rope.state[:, :2].astype(float)))
        assert len(rope.info["crossing_deg"]) == k
        assert all(0 <= a <= 90 for a in rope.info["crossing_deg"])
        assert all(0 <= e <= 0.35 for e in rope.info["crossing_end_m"])


def test_crossing_geometry_of_a_right_angle_near_an_end():
    p = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0.05, 0.1, 0], [0.05, -0.1, 0]],
                 np.float64)
    g = crossing_geometry(p)
    assert g["crossing_deg"] == pytest.approx([90.0])
    assert g["crossing_end_m"] == pytest.approx([0.05])  # 5 cm from the first end


def test_default_draw_is_unchanged():
    """random_rope without `crossings` draws what it drew before issue 37 (its stream)."""
    a = random_rope(np.random.default_rng(11))
    rng = np.random.default_rng(11)
    b = random_rope(rng, crossings=None)
    assert np.array_equal(a.state, b.state) and a.info == b.info == {}


def test_crossing_set_is_mostly_crossings_and_tagged():
    frames = list(crossing_frames(12, seed=3))
    tags = [f.tags for f in frames]
    assert np.mean([t["crossings"] > 0 for t in tags]) >= 0.5
    assert all(t["crossings"] == f.rope.crossings for t, f in zip(tags, frames))
    assert all(contrast(t["rope"], t["table"]) >= 25 for t in tags)
    assert all(not t["low_contrast"] or contrast(t["rope"], t["table"]) < 45 for t in tags)
    assert sum(c > 0 for c in CROSSING_COUNTS) / len(CROSSING_COUNTS) >= 0.3


def test_first_robustness_set_and_sequences_are_unchanged():
    """Pinned to the bytes main (de3f341) rendered before the frame helper was shared with the
    crossing set: three frames of seed 0 and the first recording of 3 frames."""
    import hashlib

    fr = list(robustness_frames(3, 0))
    assert [f"{f.tags['rope']}/{f.tags['table']}" for f in fr] == \
        ["red/oak", "white/grey_blue", "red/beige"]
    digest = hashlib.sha1(b"".join(f.frame.color.tobytes() + f.frame.depth.tobytes()
                                   for f in fr)).hexdigest()
    assert digest.startswith("4855a7f4962053d6")
    seq = next(robustness_sequences(1, 3, 0))
    digest = hashlib.sha1(b"".join(f.frame.color.tobytes() for f in seq.frames)).hexdigest()
    assert digest.startswith("acbd7ee0894ae51e")


def test_crossing_set_is_as_hard_as_issue_37_asks():
    """2-3 crossings in most frames, shallow (< 30 deg) and steep (> 60 deg) crossings,
    crossings near an end (< 60 mm), crossing frames >= 30 %: the ropes as crossing_frames
    draws them (CROSSING_COUNTS, random_rope(crossings=k)), without rendering."""
    rng = np.random.default_rng(5)
    ropes = []
    while len(ropes) < 30:
        k = int(rng.choice(CROSSING_COUNTS))
        try:
            ropes.append(random_rope(rng, crossings=k, lift=False))
        except RuntimeError:
            continue
    counts = np.array([r.crossings for r in ropes])
    angles = np.concatenate([r.info["crossing_deg"] for r in ropes if r.crossings])
    ends = np.concatenate([r.info["crossing_end_m"] for r in ropes if r.crossings])
    assert (counts > 0).mean() >= 0.3 and (counts >= 2).mean() >= 0.5
    assert (angles < 30).any() and (angles > 60).any()
    assert (ends < 0.06).sum() >= 3
