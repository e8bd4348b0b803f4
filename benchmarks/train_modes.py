"""The trainer's step modes on one dataset: eager and CUDA graph from the same seed, side by side.

    python benchmarks/train_modes.py DATASET --device cuda:0 [--steps 200]

Trains the same run twice for `--steps` optimisation steps (whole-episode windows, the paper's
batch 32), once with `step="eager"` and once with `step="graph"`, and prints each one's wall
time, steps/s and final one-step validation RMSE, so the graph's speed-up is measured on real
windows through the real trainer (padding, data gathering, logging), not only on synthetic
batches (`benchmarks/train_throughput.py`).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from dlo_data.models.train import TrainConfig, train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--modes", nargs="+", default=["eager", "graph"])
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    rows = []
    for mode in a.modes:
        with tempfile.TemporaryDirectory() as run:
            cfg = TrainConfig(device=a.device, max_steps=a.steps, step=mode, log_every=10)
            t0 = time.perf_counter()
            out = train(a.dataset, Path(run) / "run", cfg, progress=False)
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            wall = time.perf_counter() - t0
            log = [json.loads(line) for line in (Path(run) / "run" / "metrics.jsonl").open()]
            losses = [r["loss"] for r in log if r["kind"] == "train"]
        row = {"mode": mode, "steps": out["step"], "wall_s": wall,
               "steps_per_s": out["step"] / wall, "val_rmse_mm": out["val_rmse_mm"],
               "first_logged_losses": losses[:3]}
        rows.append(row)
        print(f"{mode:>6}: {out['step']} steps in {wall:.1f} s ({row['steps_per_s']:.1f} steps/s "
              f"with set-up and validation), val one-step RMSE {out['val_rmse_mm']:.3f} mm, "
              f"losses at steps 10/20/30 {[round(v, 4) for v in losses[:3]]}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
