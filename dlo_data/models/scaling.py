"""Data-scaling curves: open-loop RMSE at t = 1, 10, 50 against the training transitions.

The science check of the toolkit (docs/models.md, 'Does the data teach the model?'): ForwardDLO
trained on 1 %, 10 % and 100 % of a generated training set, each evaluated open loop on the same
held-out test episodes, with zero-order hold beside it and the paper's simulated figure (22.3 mm
RMSE at t = 50 after training on 2.42 M transitions; paper Sec. V-A, Fig. 4) drawn on the plot.
Inputs are the run folders `dlo-data train` wrote and the `rmse.json` reports of `dlo-data eval`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

PAPER_T50_MM = 22.3
PAPER_TRANSITIONS = 2_419_200
PAPER_EPISODES = 43_200
STEPS = (1, 10, 50)


@dataclass
class ScalingPoint:
    """One trained run: how much it saw and how well it predicts open loop."""

    run: str
    fraction: float
    train_episodes: int
    train_transitions: int
    steps_trained: int
    minutes: float
    test_episodes: int
    rmse_mm: dict[int, float]
    rmse_se_mm: dict[int, float]
    zoh_mm: dict[int, float]
    steps_per_s: float
    transitions_per_s: float


def _metrics(run: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]


def point(run: Path, report: Path, train_transitions: int) -> ScalingPoint:
    """A scaling point from a run folder and its open-loop report (`rmse.json`)."""
    rows = _metrics(run)
    start = next(r for r in rows if r["kind"] == "start")
    last = [r for r in rows if r["kind"] in ("epoch", "stop")][-1]
    cfg = start["config"]
    ev = json.loads(report.read_text())
    steps = ev["steps"]

    def at(key: str) -> dict[int, float]:
        return {t: float(ev[key][steps.index(t)]) for t in STEPS if t in steps}

    elapsed = float(last["elapsed_s"])
    sps = float(last["step"]) / elapsed if elapsed > 0 else 0.0
    windows = int(start["train_windows"])
    per_window = train_transitions / max(windows, 1)  # whole-episode windows: transitions each
    return ScalingPoint(
        run=str(run), fraction=float(cfg.get("train_fraction", 1.0)), train_episodes=windows,
        train_transitions=int(train_transitions), steps_trained=int(last["step"]),
        minutes=elapsed / 60, test_episodes=int(ev["episodes"]), rmse_mm=at("model_mm"),
        rmse_se_mm=at("model_se_mm"), zoh_mm=at("zoh_mm"), steps_per_s=sps,
        transitions_per_s=sps * int(cfg["batch_size"]) * per_window)


def paper_regime_hours(p: ScalingPoint, batch: int = 32, epochs: int = 200,
                       train_share: float = 0.85) -> float:
    """Projected wall time of the paper's regime (200 epochs over 43,200 episodes' training
    share, batch 32, whole-episode windows) at this run's measured steps/s."""
    steps = epochs * (PAPER_EPISODES * train_share) / batch
    return steps / p.steps_per_s / 3600 if p.steps_per_s > 0 else float("inf")


def table(points: list[ScalingPoint]) -> str:
    head = ("| training share | train episodes | train transitions | steps | minutes | "
            + " | ".join(f"RMSE t={t} mm (zoh)" for t in STEPS) + " |")
    rows = [head, "|" + "---|" * (5 + len(STEPS))]
    for p in sorted(points, key=lambda q: q.train_transitions):
        cells = [f"{p.rmse_mm[t]:.2f} +/- {p.rmse_se_mm[t]:.2f} ({p.zoh_mm[t]:.2f})"
                 if t in p.rmse_mm else "-" for t in STEPS]
        rows.append(f"| {p.fraction:g} | {p.train_episodes:,} | {p.train_transitions:,} | "
                    f"{p.steps_trained:,} | {p.minutes:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def plot(points: list[ScalingPoint], path: Path, title: str = "",
         longer: list[ScalingPoint] | None = None, longer_label: str = "longer training"
         ) -> Path:
    """RMSE at t = 1, 10, 50 against training transitions (log x), hold dashed, paper marked.

    `longer`: runs on the same data trained for longer, drawn as open markers at their own
    transitions, so the figure shows whether data or training time limits the error.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = sorted(points, key=lambda q: q.train_transitions)
    x = [p.train_transitions for p in pts]
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for t, colour in zip(STEPS, ("#1d4ed8", "#059669", "#c026d3")):
        have = [p for p in pts if t in p.rmse_mm]
        if not have:
            continue
        xs = [p.train_transitions for p in have]
        ax.errorbar(xs, [p.rmse_mm[t] for p in have], yerr=[p.rmse_se_mm[t] for p in have],
                    marker="o", color=colour, capsize=3, label=f"ForwardDLO, t = {t}")
        ax.plot(xs, [p.zoh_mm[t] for p in have], ls="--", color=colour, alpha=0.6,
                label=f"zero-order hold, t = {t}")
    for t, colour in zip(STEPS, ("#1d4ed8", "#059669", "#c026d3")):
        have = [p for p in (longer or []) if t in p.rmse_mm]
        if have:
            ax.errorbar([p.train_transitions for p in have], [p.rmse_mm[t] for p in have],
                        yerr=[p.rmse_se_mm[t] for p in have], marker="s", mfc="white",
                        color=colour, capsize=3, ls="none", label=f"{longer_label}, t = {t}")
    ax.plot([PAPER_TRANSITIONS], [PAPER_T50_MM], marker="*", ms=14, color="#c026d3", ls="none",
            label=f"paper, t = 50 ({PAPER_T50_MM} mm at 2.42 M)")
    ax.axhline(PAPER_T50_MM, color="#c026d3", lw=0.8, alpha=0.4)
    ax.set_xscale("log")
    ax.set_xlim(min(x + [PAPER_TRANSITIONS]) / 2, PAPER_TRANSITIONS * 2)
    ax.set_xlabel("training transitions")
    ax.set_ylabel("open-loop RMSE on held-out episodes (mm)")
    ax.set_title(title or "data scaling")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write(points: list[ScalingPoint], out: Path, title: str = "",
          longer: list[ScalingPoint] | None = None) -> dict[str, Path]:
    """scaling.json, scaling.md (the table plus the paper-regime projection) and scaling.png.

    `longer`: runs on the same data as some of `points` trained for longer; they are in the
    table and the JSON (with `"longer": true`) and drawn as open markers."""
    out.mkdir(parents=True, exist_ok=True)
    longer = longer or []
    paths = {"json": out / "scaling.json", "md": out / "scaling.md", "png": out / "scaling.png"}
    rows = [asdict(p) for p in points] + [{**asdict(p), "longer": True} for p in longer]
    paths["json"].write_text(json.dumps(rows, indent=2))
    full = max(points, key=lambda q: q.train_transitions)
    lines = [table(points + longer), "",
             f"trainer throughput (largest run): {full.steps_per_s:.1f} steps/s, "
             f"{full.transitions_per_s:,.0f} transitions/s; the paper's regime (200 epochs over "
             f"{PAPER_EPISODES:,} episodes, batch 32) projects to "
             f"{paper_regime_hours(full):.2f} h at that rate"]
    paths["md"].write_text("\n".join(lines) + "\n")
    plot(points, paths["png"], title, longer=longer)
    return paths
