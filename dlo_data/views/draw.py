"""Drawing one episode on a matplotlib axis: rope over time, grasp points, commanded deltas.

Shared by `dlo-data view` and the card's example grid so both look the same. Hand colours match
the MCAP scene markers: left blue, right orange.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dlo_data.schema import HANDS

HAND_COLORS = ("#1d4ed8", "#c026d3")  # left, right: as the viewer (viewer.js) and MCAP markers
HAND_NAMES = HANDS
# An episode of 6,000 steps took minutes to draw and came out solid black: at most this many
# states and actions are drawn, evenly spaced with the first and last always among them.
MAX_DRAWN_STATES = 60
MAX_DRAWN_ACTIONS = 30


def drawn_steps(n: int, limit: int) -> np.ndarray:
    """The indices of 0 .. n-1 that are drawn: all of them up to `limit`, else `limit` evenly
    spaced ones including both ends (drawing time and ink stay bounded, whatever n)."""
    if n <= limit:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, limit).round().astype(np.int64))


def pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as exc:
        from dlo_data.errors import MissingDependencyError

        raise MissingDependencyError("drawing needs matplotlib: pip install 'dlo-data[plot]'"
                                     ) from exc
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


Box = tuple[tuple[float, float], tuple[float, float]]


def limits(states: np.ndarray, pad: float = 0.03) -> Box:
    """Square xy limits holding every state of an episode."""
    xy = states[..., :2].reshape(-1, 2)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    c, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2 + pad, 0.05)
    return (c[0] - half, c[0] + half), (c[1] - half, c[1] + half)


def draw_actions(ax: Any, state: np.ndarray, active: np.ndarray, index: np.ndarray,
                 delta: np.ndarray, *, alpha: float = 1.0, size: float = 30) -> None:
    """Grasp point and commanded delta arrow of each active hand, on `state`."""
    for h in range(2):
        if not active[h]:
            continue
        p = state[int(index[h]), :2]
        ax.scatter([p[0]], [p[1]], s=size, color=HAND_COLORS[h], zorder=4, alpha=alpha,
                   edgecolors="white", linewidths=0.5)
        ax.annotate("", xy=(p[0] + delta[h, 0], p[1] + delta[h, 1]), xytext=(p[0], p[1]),
                    arrowprops={"arrowstyle": "-|>", "color": HAND_COLORS[h], "lw": 1.4,
                                "alpha": alpha, "shrinkA": 0, "shrinkB": 0}, zorder=5)


def draw_episode(ax: Any, states: np.ndarray, active: np.ndarray, index: np.ndarray,
                 delta: np.ndarray, *, title: str | None = None, legend: bool = False) -> None:
    """The states light (t = 0) to dark (t = T), each action drawn on its start state; a long
    episode is subsampled to `MAX_DRAWN_STATES` states and `MAX_DRAWN_ACTIONS` actions (the
    title says how many were drawn)."""
    from matplotlib.collections import LineCollection

    plt = pyplot()
    n = states.shape[0]
    cmap = plt.get_cmap("Greys")
    shown = drawn_steps(n, MAX_DRAWN_STATES)
    colors = [cmap(0.25 + 0.75 * t / max(n - 1, 1)) for t in shown]
    ax.add_collection(LineCollection(list(states[shown, :, :2]), colors=colors, linewidths=1.2,
                                     zorder=2))
    ax.plot(states[0, 0, 0], states[0, 0, 1], "o", ms=3, color="#2ca02c", zorder=3)
    acts = drawn_steps(active.shape[0], MAX_DRAWN_ACTIONS)
    for t in acts:
        draw_actions(ax, states[t], active[t], index[t], delta[t], alpha=0.85, size=14)
    if title and len(shown) < n:
        title = f"{title}\n({len(shown)} of {n} states, {len(acts)} actions drawn)"
    (x0, x1), (y0, y1) = limits(states)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    if title:
        ax.set_title(title, fontsize=8)
    if legend:
        ax.legend(handles=legend_handles(), fontsize=7, loc="best")


def legend_handles() -> list[Any]:
    """The hands' and the rope's legend entries of `draw_episode`."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=HAND_COLORS[h], marker="o", lw=1.4,
                      label=f"{HAND_NAMES[h]} hand") for h in range(2)]
    handles.append(Line2D([], [], color="0.3", lw=1.2, label="rope, light to dark = time"))
    return handles
