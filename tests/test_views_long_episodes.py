"""Figures of long episodes take bounded time and stay readable (issue 35 item 4): a release of
6,000-step episodes took 876 s and its example figure came out solid black, because every
state and action of every example was drawn."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode

pytest.importorskip("matplotlib")
Image = pytest.importorskip("PIL.Image")

T = 2000


def test_drawn_steps_keep_both_ends_and_the_bound() -> None:
    from dlo_data.views.draw import drawn_steps

    assert drawn_steps(5, 60).tolist() == [0, 1, 2, 3, 4]
    idx = drawn_steps(6001, 60)
    assert len(idx) == 60 and idx[0] == 0 and idx[-1] == 6000 and np.all(np.diff(idx) > 0)


def test_a_long_episode_draws_a_bounded_number_of_states_and_actions() -> None:
    from dlo_data.views.draw import MAX_DRAWN_ACTIONS, MAX_DRAWN_STATES, draw_episode, pyplot

    ep = random_episode(0, T, seed=3)
    fig, ax = pyplot().subplots()
    draw_episode(ax, np.asarray(ep.states), ep.active, ep.index, ep.delta, title="long")
    lines = sum(len(c.get_segments()) for c in ax.collections if hasattr(c, "get_segments"))
    assert lines == MAX_DRAWN_STATES  # was one Line2D per state: T + 1
    assert len(ax.lines) <= 2
    assert len(ax.texts) <= 2 * MAX_DRAWN_ACTIONS  # one arrow per active hand and drawn action
    assert f"{MAX_DRAWN_STATES} of {T + 1} states" in ax.get_title()
    pyplot().close(fig)


def test_view_gif_of_a_long_episode_has_a_bounded_frame_count(tmp_path: Path) -> None:
    from dlo_data.views.episode import MAX_FRAMES, view_episode

    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "sim"}, write_mcap=False) as w:
        w.add(random_episode(0, 400, seed=1))
    view_episode(root, 0, tmp_path / "ep.gif")
    with Image.open(tmp_path / "ep.gif") as im:
        assert im.n_frames == MAX_FRAMES  # was T + 1 = 401 frames
