"""The card's example figure of a release with one episode (a motion-capture take): its title
fits the figure and the legend does not cover the rope (issue 35, item 4, as a user saw it)."""

from __future__ import annotations

from typing import Any

import numpy as np
from _ingest_helpers import nudge, rope_state

from dlo_data.ingest import from_arrays
from dlo_data.views import figures


def test_one_episode_examples_title_fits_and_legend_is_off_the_axes(tmp_path, monkeypatch):
    rng = np.random.default_rng(4)
    st = [rope_state(rng)]
    for _ in range(5):
        st.append(nudge(st[-1], rng))
    from_arrays(tmp_path / "ds", np.stack(st), name="take", active=np.array([[True, False]] * 5),
                index=np.array([[69, 0]] * 5), delta=np.tile([[0.004, 0], [0, 0]], (5, 1, 1)))
    got: list[Any] = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: got.append(fig))
    figures.plot_examples(tmp_path / "ds", tmp_path / "examples.png")
    fig = got[0]
    renderer = fig.canvas.get_renderer()
    fig.draw(renderer)
    page = fig.bbox
    title = fig._suptitle.get_window_extent(renderer)
    assert title.x0 >= page.x0 and title.x1 <= page.x1, (title, page)
    axes = [a for a in fig.axes if a.get_visible() and a.axison]
    legends = [lg for a in fig.axes for lg in [a.get_legend()] if lg] + list(fig.legends)
    assert legends
    for lg in legends:
        box = lg.get_window_extent(renderer)
        for ax in axes:
            assert not box.overlaps(ax.get_window_extent(renderer)), "legend covers a panel"
