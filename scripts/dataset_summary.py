"""Physics summary of a generated dataset: grasp accuracy, settling and regeneration events.

    python scripts/dataset_summary.py DATASET
"""

from __future__ import annotations

import sys

import numpy as np

from dlo_data import open_dataset


def main(path: str) -> None:
    ds = open_dataset(path)
    diags = [ep.diagnostics for ep in ds.episodes(diagnostics=True)]

    def gather(*names: str) -> np.ndarray:
        arr = np.concatenate([d[n].astype(np.float64) for d in diags for n in names if n in d])
        return arr[np.isfinite(arr)]

    err = gather("left_target_error", "right_target_error")
    settle, timed_out, motion = (gather("settle_time"), gather("settle_timed_out"),
                                 gather("max_motion"))
    print(f"{path}: {ds.n_episodes} episodes, {ds.n_transitions} transitions")
    print(f"grasp error mm: median {1e3 * np.median(err):.2f}  "
          f"p95 {1e3 * np.percentile(err, 95):.2f}  max {1e3 * err.max():.2f}  (n={err.size})")
    print(f"settle s: mean {settle.mean():.3f}  median {np.median(settle):.3f}  p90 "
          f"{np.percentile(settle, 90):.3f}  timed out {100 * timed_out.mean():.2f} %")
    print(f"max motion at record mm: median {1e3 * np.median(motion):.4f}  "
          f"max {1e3 * motion.max():.4f}")
    print(f"events: {ds.manifest.events}")


if __name__ == "__main__":
    main(sys.argv[1])
