"""`dlo-data view`: one episode as a still (.png) or an animation (.gif, .mp4).

The still overlays every state (light to dark over time) with each action drawn on the state it
leaves; an animation shows one transition per frame: s_t solid, s_t+1 dashed, the grasp points
and the commanded delta arrows of u_t, left hand blue, right hand orange. Long episodes are
subsampled (`draw.MAX_DRAWN_STATES` states in a still, `MAX_FRAMES` transitions in an
animation, evenly spaced, first and last kept), so drawing time is bounded.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.errors import DloDataError, MissingDependencyError
from dlo_data.store.atomic import tmp_path_for
from dlo_data.views.draw import (
    HAND_COLORS,
    HAND_NAMES,
    draw_actions,
    draw_episode,
    drawn_steps,
    limits,
    pyplot,
)

_FRAME_MS = 600
MAX_FRAMES = 60  # an animation shows at most this many transitions, evenly spaced


def _frame(ep: Any, t: int, box: Any, title: str, ax: Any) -> None:
    """Draw transition t (or the last state when t == T) on `ax`, cleared first."""
    ax.clear()
    s = np.asarray(ep.states)
    ax.plot(s[t, :, 0], s[t, :, 1], "-", color="0.15", lw=2.0, label=f"s_{t}")
    ax.plot(s[t, 0, 0], s[t, 0, 1], "o", ms=4, color="#2ca02c")
    if t < ep.n_transitions:
        ax.plot(s[t + 1, :, 0], s[t + 1, :, 1], "--", color="0.6", lw=1.2, label=f"s_{t + 1}")
        draw_actions(ax, s[t], ep.active[t], ep.index[t], ep.delta[t], size=40)
        for h in range(2):
            if ep.active[t, h]:
                d = ep.delta[t, h] * 1e3
                ax.plot([], [], color=HAND_COLORS[h], marker="o", label=(
                    f"{HAND_NAMES[h]}: segment {int(ep.index[t, h])}, "
                    f"delta ({d[0]:.1f}, {d[1]:.1f}) mm"))
    (x0, x1), (y0, y1) = box
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title} · step {t}/{ep.n_transitions}", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")


def _png_bytes(fig: Any, *, close: bool = True) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    if close:
        pyplot().close(fig)
    return buf.getvalue()


def _frames(ep: Any, title: str) -> list[Any]:
    from PIL import Image

    box = limits(np.asarray(ep.states))
    # one figure, redrawn; fixed margins: a constrained layout per frame was half the time
    fig, ax = pyplot().subplots(figsize=(5, 5))
    fig.subplots_adjust(left=0.15, right=0.97, bottom=0.1, top=0.94)
    imgs = []
    try:
        for t in drawn_steps(ep.n_transitions + 1, MAX_FRAMES):  # bounded for long episodes
            _frame(ep, int(t), box, title, ax)
            img = Image.open(io.BytesIO(_png_bytes(fig, close=False)))
            imgs.append(img.convert("RGB"))
    finally:
        pyplot().close(fig)
    return imgs


def _write_gif(ep: Any, title: str, tmp: Path) -> None:
    try:
        import PIL  # noqa: F401
    except ImportError as exc:
        raise MissingDependencyError("a .gif needs pillow: pip install pillow") from exc
    frames = _frames(ep, title)
    frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:],
                   duration=_FRAME_MS, loop=0)


def _mp4_plugin() -> str | None:
    """An imageio plugin that can encode H.264 here: PyAV, else the ffmpeg binary."""
    try:
        import imageio.v3  # noqa: F401
    except ImportError:
        return None
    for module, plugin in (("av", "pyav"), ("imageio_ffmpeg", "FFMPEG")):
        try:
            __import__(module)
            return plugin
        except ImportError:
            continue
    return None


def _write_mp4(ep: Any, title: str, tmp: Path) -> None:
    plugin = _mp4_plugin()
    if plugin is None:
        raise MissingDependencyError("an .mp4 needs imageio with PyAV or imageio-ffmpeg (pip "
                                     "install imageio av); write a .gif instead")
    import imageio.v3 as iio

    frames = [np.asarray(f) for f in _frames(ep, title)]
    h, w = (d - d % 2 for d in frames[0].shape[:2])  # H.264 wants even sizes
    frames = [f[:h, :w] for f in frames]
    fps = 1000 / _FRAME_MS
    if plugin == "pyav":
        iio.imwrite(tmp, frames, plugin="pyav", extension=".mp4", codec="libx264", fps=fps)
    else:
        iio.imwrite(tmp, frames, plugin="FFMPEG", extension=".mp4", fps=fps)


def view_episode(path: str | Path, episode: int, out: str | Path) -> Path:
    """Draw episode `episode` of the dataset at `path` into `out` (.png, .gif or .mp4)."""
    from dlo_data.opener import open_dataset

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".png", ".gif", ".mp4"):
        raise DloDataError(f"cannot write {suffix or 'a file without suffix'}: use .png, .gif or "
                           ".mp4", file=str(out))
    ds = open_dataset(path)
    ep = ds.episode(episode, diagnostics=False)
    title = f"episode {episode} · {ep.source} · {ep.rope_id}"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(out)
    try:
        if suffix == ".png":
            plt = pyplot()
            fig, ax = plt.subplots(figsize=(6, 6), layout="constrained")
            draw_episode(ax, np.asarray(ep.states), ep.active, ep.index, ep.delta,
                         title=f"{title} · {ep.n_transitions} transitions", legend=True)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            tmp.write_bytes(_png_bytes(fig))
        elif suffix == ".gif":
            _write_gif(ep, title, tmp)
        else:
            _write_mp4(ep, title, tmp)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
