"""Physics summary of a generated dataset: grasp accuracy, settling and regeneration events.

    python scripts/dataset_summary.py DATASET
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq


def column(files: list[Path], name: str) -> np.ndarray:
    vals = [pq.read_table(f, columns=[name]).column(0).to_numpy(zero_copy_only=False)
            for f in files]
    arr = np.concatenate(vals).astype(np.float64)
    return arr[np.isfinite(arr)]


def main(root: Path) -> None:
    files = sorted(root.glob("data/**/*.parquet"))
    manifest = json.loads((root / "manifest.json").read_text())
    err = np.concatenate([column(files, "left_target_error"), column(files, "right_target_error")])
    settle = column(files, "settle_time")
    timed_out = column(files, "settle_timed_out")
    motion = column(files, "max_motion")
    print(f"{root}: {manifest['totals']}")
    print(f"grasp error mm: median {1e3 * np.median(err):.2f}  "
          f"p95 {1e3 * np.percentile(err, 95):.2f}  max {1e3 * err.max():.2f}  (n={err.size})")
    print(f"settle s: mean {settle.mean():.3f}  median {np.median(settle):.3f}  p90 "
          f"{np.percentile(settle, 90):.3f}  timed out {100 * timed_out.mean():.2f} %")
    print(f"max motion at record mm: median {1e3 * np.median(motion):.4f}  "
          f"max {1e3 * motion.max():.4f}")
    print(f"events: {manifest.get('events', manifest.get('extra', {}).get('events', {}))}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
