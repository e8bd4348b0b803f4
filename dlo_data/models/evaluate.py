"""Open-loop evaluation as in the paper's Sec. V-A.

From each episode's first state the model predicts every next state from its own previous
prediction, with the commanded drags re-applied to the rollout's grasped segments; no ground
truth enters after the initial state. The zero-order hold (the rope does not move) is the
reference. RMSE is over segments and coordinates, per episode and horizon step, then averaged
over episodes (with its standard error), as the paper's curves are means over episodes.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dlo_data.models.forwarddlo import ForwardDLO

REPORT_STEPS = (1, 2, 5, 10, 20, 30, 40, 50)


@dataclass
class OpenLoopResult:
    """Per horizon step t = 1..H: episodes scored, mean RMSE (mm) and its standard error."""

    steps: list[int]
    n: list[int]
    model_mm: list[float]
    model_se_mm: list[float]
    zoh_mm: list[float]
    zoh_se_mm: list[float]
    episodes: int

    def at(self, t: int) -> dict[str, float]:
        i = self.steps.index(t)
        return {"t": t, "n": self.n[i], "model_mm": self.model_mm[i], "zoh_mm": self.zoh_mm[i]}

    def table(self, steps: tuple[int, ...] = REPORT_STEPS) -> str:
        rows = [f"{'t':>4} {'episodes':>8} {'model mm':>10} {'zoh mm':>10} {'model/zoh':>9}"]
        last = self.steps[-1] if self.steps else 0
        if last and last not in steps:  # the horizon reached: always its own row
            steps = tuple(t for t in steps if t < last) + (last,)
        for t in steps:
            if t not in self.steps:
                continue
            i = self.steps.index(t)
            ratio = self.model_mm[i] / self.zoh_mm[i] if self.zoh_mm[i] > 0 else float("nan")
            rows.append(f"{t:>4} {self.n[i]:>8} {self.model_mm[i]:>10.2f} "
                        f"{self.zoh_mm[i]:>10.2f} {ratio:>9.3f}")
        return "\n".join(rows)


def _mean_se(x: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = valid.sum(0)
    mean = np.where(n > 0, (x * valid).sum(0) / np.maximum(n, 1), np.nan)
    var = ((x - mean) ** 2 * valid).sum(0) / np.maximum(n - 1, 1)
    return n, mean, np.sqrt(var / np.maximum(n, 1))


@torch.no_grad()
def open_loop(
    model: ForwardDLO,
    dataset: str | Path,
    *,
    episodes: list[int] | None = None,
    horizon: int = 50,
    batch_size: int = 256,
    device: str | torch.device = "cpu",
) -> OpenLoopResult:
    """Roll the model out open loop over `episodes` (all when None) of a dataset folder."""
    from dlo_data.torch_data import EpisodeDataset

    ds = EpisodeDataset(dataset, episodes=episodes)
    model = model.to(device).eval()
    err_m, err_z, valid = [], [], []
    for start in range(0, len(ds), batch_size):
        b = ds[np.arange(start, min(start + batch_size, len(ds)))]
        h = min(horizon, b["active"].shape[1])
        b = {k: v.to(device) for k, v in b.items()}
        states, mask = b["states"][:, : h + 1], b["mask"][:, :h]
        pred = model.rollout(states[:, 0], b["active"][:, :h], b["index"][:, :h],
                             b["delta"][:, :h])
        truth = states[:, 1:]
        err_m.append(_pad((pred[:, 1:] - truth).pow(2).mean((-1, -2)).sqrt(), horizon))
        err_z.append(_pad((states[:, :1] - truth).pow(2).mean((-1, -2)).sqrt(), horizon))
        valid.append(_pad(mask.to(truth.dtype), horizon))
    em, ez, v = (torch.cat(x).cpu().double().numpy() for x in (err_m, err_z, valid))
    reach = int(np.flatnonzero(v.sum(0) > 0).max()) + 1 if v.any() else 0
    n, mm, mse = _mean_se(em[:, :reach] * 1000, v[:, :reach])
    _, zm, zse = _mean_se(ez[:, :reach] * 1000, v[:, :reach])
    return OpenLoopResult(list(range(1, reach + 1)), [int(x) for x in n], mm.tolist(),
                          mse.tolist(), zm.tolist(), zse.tolist(), len(ds))


def _pad(x: torch.Tensor, horizon: int) -> torch.Tensor:
    """(B, h) -> (B, horizon), zeros past h (masked out by `valid`)."""
    if x.shape[1] == horizon:
        return x
    return torch.nn.functional.pad(x, (0, horizon - x.shape[1]))


def plot(result: OpenLoopResult, path: Path, title: str = "") -> Path:
    """Mean RMSE per horizon step with standard-error bands, model vs zero-order hold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(result.steps)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for name, m, se in (("ForwardDLO", result.model_mm, result.model_se_mm),
                        ("zero-order hold", result.zoh_mm, result.zoh_se_mm)):
        m_, se_ = np.asarray(m), np.asarray(se)
        ax.plot(t, m_, label=name)
        ax.fill_between(t, m_ - se_, m_ + se_, alpha=0.25)
    ax.set_xlabel("horizon step t")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole transitions
    ax.set_ylabel("RMSE (mm)")
    ax.set_title(title or f"open-loop rollouts, {result.episodes} episodes")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(result: OpenLoopResult, out: Path, title: str = "",
                 meta: dict[str, Any] | None = None) -> dict[str, Path]:
    """rmse.json, rmse.csv (every step) and rmse.png into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "rmse.json", "csv": out / "rmse.csv", "png": out / "rmse.png"}
    paths["json"].write_text(json.dumps({**(meta or {}), **asdict(result)}, indent=2,
                                        default=_nan_safe))
    with paths["csv"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "episodes", "model_mm", "model_se_mm", "zoh_mm", "zoh_se_mm"])
        for row in zip(result.steps, result.n, result.model_mm, result.model_se_mm,
                       result.zoh_mm, result.zoh_se_mm):
            w.writerow(row)
    plot(result, paths["png"], title)
    return paths


def _nan_safe(x: Any) -> Any:
    return None if isinstance(x, float) and math.isnan(x) else x
