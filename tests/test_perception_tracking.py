"""Tracking across frames: the previous state keeps the end order and rejects wrong jumps."""

from __future__ import annotations

import numpy as np
import pytest
from _ingest_helpers import random_state

from dlo_data.ingest import perceive_frames as pf
from dlo_data.perception.tracking import jump_m, jump_problem, plausible_move_m


def _line(n: int = 70, x0: float = -0.2, y: float = 0.0) -> np.ndarray:
    return np.column_stack([np.linspace(x0, x0 + 0.4, n), np.full(n, y), np.zeros(n)])


def test_jump_is_order_invariant_and_widens_with_the_gap():
    a = _line()
    assert jump_m(a[::-1], a) == 0.0
    b = a + [0.0, 0.2, 0.0]
    assert jump_m(b, a) == pytest.approx(0.2)
    assert "jumps 200 mm" in jump_problem(b, a, 0.02, 1, previous_frame=4)
    assert "frame 4" in jump_problem(b, a, 0.02, 1, previous_frame=4)
    assert jump_problem(b, a, 0.02, steps=8) == ""  # 8 actions of 2 cm + slack reach 0.21 m
    assert plausible_move_m(0.02, 8) == pytest.approx(0.21)
    assert jump_problem(b, None, 0.02) == ""  # the single-image path: nothing to agree with


def _render(state, camera, seed):
    return pf.render_frame(state, camera, seed=seed)


@pytest.mark.slow
def test_rendered_sequence_keeps_end_order_and_fails_only_the_wrong_frame():
    rng = np.random.default_rng(3)
    camera = pf.preset_camera("d435")
    start = random_state(rng)
    step = np.array([0.008, 0.004, 0.0])
    truth = [start + k * step for k in range(6)]
    other = random_state(np.random.default_rng(11))  # a different rope lay: a wrong trace
    assert jump_m(other, truth[2]) > 0.06
    frames = [_render(s, camera, seed=k) for k, s in enumerate(truth)]
    frames[3] = _render(other, camera, seed=3)
    perceiver = pf.FramePerceiver("default")
    previous, seen = None, []
    for k, (color, depth) in enumerate(frames):
        got = perceiver.perceive(color, depth, camera, previous, file="seq", frame=k,
                                 max_step_m=0.01)
        seen.append(got)
        if got.status != "fail":
            previous = got.points
    assert seen[3].status == "fail" and "jumps" in seen[3].reason and "frame 2" in seen[3].reason
    good = [k for k in range(6) if k != 3]
    assert all(seen[k].status != "fail" for k in good), [seen[k].reason for k in good]
    # one end order through the whole recording, across the rejected frame
    direct = [np.linalg.norm(seen[k].points[0] - truth[k][0]) for k in good]
    reverse = [np.linalg.norm(seen[k].points[0] - truth[k][-1]) for k in good]
    assert all(d < 0.01 for d in direct) or all(r < 0.01 for r in reverse), (direct, reverse)
    for k in good:
        assert jump_m(seen[k].points, truth[k]) < 0.005
    # the same wrong frame on its own (no previous state) is not a tracking failure
    alone = pf.FramePerceiver("default").perceive(*frames[3], camera, None, frame=3)
    assert "jumps" not in alone.reason
