"""The card figures (`dlo-data plot`): action split, |delta| and grasp-index histograms, examples.

They read the statistics the store already keeps (no shard scan) except the example grid, which
draws a few episodes per config. Works on a release (per-config stats in meta/stats.json) and on
a plain dataset folder (the manifest's stats, labelled by source).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.release import layout as L
from dlo_data.stats import StatsAccumulator
from dlo_data.store.atomic import tmp_path_for
from dlo_data.store.manifest import load_manifest
from dlo_data.views.draw import draw_episode, legend_handles, pyplot

CONFIG_COLORS = {"sim": "#4c72b0", "real": "#dd8452"}
_EXAMPLES_PER_CONFIG = 4


def config_stats(root: Path) -> dict[str, StatsAccumulator]:
    path = root / L.STATS
    if path.exists():  # a release: per-config statistics over all splits
        doc = json.loads(path.read_text())["all"]
        return {c: StatsAccumulator.from_dict(d) for c, d in doc.items()}
    m = load_manifest(root)
    label = "+".join(sorted(set(m.episodes.source))) or "dataset"
    return {label: StatsAccumulator.from_dict(m.stats)}


def _save(fig: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(path)
    fig.savefig(tmp, dpi=110, format="png")
    tmp.replace(path)
    pyplot().close(fig)


def plot_action_split(stats: dict[str, StatsAccumulator], path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.2), layout="constrained")
    keys = ("left", "right", "both")
    width = 0.8 / max(len(stats), 1)
    for k, (config, acc) in enumerate(stats.items()):
        total = max(sum(acc.split.values()), 1)
        shares = [acc.split.get(x, 0) / total * 100 for x in keys]
        xs = np.arange(3) + (k - (len(stats) - 1) / 2) * width
        bars = ax.bar(xs, shares, width, label=f"{config} ({total:,} transitions)",
                      color=CONFIG_COLORS.get(config, f"C{k}"))
        for b, s, x in zip(bars, shares, keys):
            ax.text(b.get_x() + b.get_width() / 2, s + 0.8, f"{s:.1f} %\n({acc.split.get(x, 0):,})",
                    ha="center", va="bottom", fontsize=6.5)
    ax.axhline(40, color="0.5", lw=0.6, ls=":")
    ax.axhline(20, color="0.5", lw=0.6, ls=":")
    ax.set_xticks(range(3), ["left hand only", "right hand only", "both hands"])
    ax.set_ylabel("share of transitions (%)")
    ax.set_ylim(0, 65)
    ax.set_title("Action split (dotted: the paper's 40 / 40 / 20 law)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    _save(fig, path)


def plot_delta_magnitude(stats: dict[str, StatsAccumulator], path: Path, bins: int = 50) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.2), layout="constrained")
    for k, (config, acc) in enumerate(stats.items()):
        mom = acc.fields["delta_magnitude"]
        hist = mom.hist[0]
        lo, hi = mom.lo * 1e3, mom.hi * 1e3
        factor = max(len(hist) // bins, 1)
        coarse = hist[: len(hist) // factor * factor].reshape(-1, factor).sum(axis=1)
        edges = np.linspace(lo, hi, len(coarse) + 1)
        share = coarse / max(coarse.sum(), 1) * 100
        ax.stairs(share, edges, fill=True, alpha=0.45, color=CONFIG_COLORS.get(config, f"C{k}"),
                  label=f"{config} ({int(mom.count):,} active hands)")
        ax.stairs(share, edges, color=CONFIG_COLORS.get(config, f"C{k}"), lw=1.0)
    ax.axvline(5, color="0.4", lw=0.6, ls=":")
    ax.axvline(30, color="0.4", lw=0.6, ls=":")
    ax.set_xlabel("|delta| of an active hand (mm)")
    width_mm = (mom.hi - mom.lo) * 1e3 / len(coarse) if stats else 1.0
    ax.set_ylabel(f"share (%) per {width_mm:.2f} mm bin")
    ax.set_title("Commanded delta magnitude (dotted: the paper's 5-30 mm)", fontsize=9)
    ax.legend(fontsize=7)
    _save(fig, path)


def plot_grasp_index(stats: dict[str, StatsAccumulator], path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.2), layout="constrained")
    for k, (config, acc) in enumerate(stats.items()):
        h = np.asarray(acc.grasp_index_hist, dtype=float)
        share = h / max(h.sum(), 1) * 100
        ax.stairs(share, np.arange(len(h) + 1) - 0.5, color=CONFIG_COLORS.get(config, f"C{k}"),
                  fill=True, alpha=0.45, label=f"{config} ({int(h.sum()):,} grasps)")
    ax.axhline(100 / 70, color="0.4", lw=0.6, ls=":")
    ax.set_xlabel("grasped segment index (0 .. 69)")
    ax.set_ylabel("share of grasps (%)")
    ax.set_xlim(-0.5, 69.5)
    ax.set_title("Grasp index (dotted: uniform over 70 segments)", fontsize=9)
    ax.legend(fontsize=7)
    _save(fig, path)


def _example_ids(root: Path) -> dict[str, list[int]]:
    m = load_manifest(root)
    by_source: dict[str, list[int]] = {}
    for e, s in zip(m.episodes.id, m.episodes.source):
        by_source.setdefault(s, []).append(int(e))
    out = {}
    order = sorted(by_source, key=lambda s: (L.CONFIGS.index(s) if s in L.CONFIGS else 9, s))
    for s in order:
        ids = sorted(by_source[s])
        pick = np.linspace(0, len(ids) - 1, min(_EXAMPLES_PER_CONFIG, len(ids))).round()
        out[s] = [ids[int(i)] for i in dict.fromkeys(pick)]
    return out


def plot_examples(root: Path, path: Path) -> None:
    from dlo_data.opener import open_dataset

    plt = pyplot()
    ds = open_dataset(root)
    picks = _example_ids(root)
    cols = max((len(v) for v in picks.values()), default=1)
    # at least 5.4 in wide: the title of a one-episode release (a motion-capture take) was cut
    fig, axes = plt.subplots(max(len(picks), 1), cols,
                             figsize=(max(2.6 * cols, 5.4), 2.7 * max(len(picks), 1) + 0.3),
                             squeeze=False, layout="constrained")
    for r, (source, ids) in enumerate(picks.items()):
        for c in range(cols):
            ax = axes[r][c]
            if c >= len(ids):
                ax.axis("off")
                continue
            ep = ds.episode(ids[c], diagnostics=False)
            draw_episode(ax, np.asarray(ep.states), ep.active, ep.index, ep.delta,
                         title=f"{source} · episode {ids[c]} · {ep.rope_id} · T={ep.n_transitions}",
                         legend=False)
    # below the panels, never over a rope (with one panel "best" still covered the states)
    fig.legend(handles=legend_handles(), fontsize=7, loc="outside lower center", ncol=3,
               frameon=False)
    fig.suptitle("Example episodes (x, y in m; green dot: segment 0)", fontsize=9)
    _save(fig, path)


def write_card_figures(root: str | Path, out: str | Path | None = None) -> list[Path]:
    """Write the four card figures; `out` defaults to the dataset's own `figures/` folder."""
    root = Path(root)
    out_dir = Path(out) if out is not None else root / L.FIGURES_DIR
    stats = config_stats(root)
    paths = {k: out_dir / Path(p).name for k, p in L.FIGURES.items()}
    plot_action_split(stats, paths["action_split"])
    plot_delta_magnitude(stats, paths["delta_magnitude"])
    plot_grasp_index(stats, paths["grasp_index"])
    plot_examples(root, paths["examples"])
    return list(paths.values())
