"""Planning throughput of ForwardDLO (paper Fig. 5A): candidates per 30 Hz control period.

    python benchmarks/planning.py                      # CPU, untrained weights (same cost)
    python benchmarks/planning.py --device cuda --run runs/gpu/run --dataset data/sim
    python benchmarks/planning.py --device cpu --device cuda --json out.json

Batch 4,225 candidate actions, 30 timed repetitions after 5 warm-up calls, one model step each
(ground on the state, advance the belief, per-segment readout). The state is the first state
of DATASET when given, else a straight rope.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch

from dlo_data.models.forwarddlo import ForwardDLO
from dlo_data.models.planning import BATCH, REPETITIONS, planning_throughput, straight_rope


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", action="append", help="cpu, cuda (repeatable); default cpu")
    p.add_argument("--run", type=Path, help="run folder (trained weights); default untrained")
    p.add_argument("--dataset", type=Path, help="take the start state from this dataset")
    p.add_argument("--batch", type=int, default=BATCH)
    p.add_argument("--reps", type=int, default=REPETITIONS)
    p.add_argument("--threads", type=int, help="CPU threads for torch")
    p.add_argument("--tf32", action="store_true",
                   help="also time CUDA with TF32 matrix products (PyTorch's default is off)")
    p.add_argument("--json", type=Path, help="also write the results here")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.run:
        from dlo_data.models.train import model_from_run

        model = model_from_run(a.run)
    else:
        model = ForwardDLO()
    state = straight_rope()
    if a.dataset:
        from dlo_data import open_dataset

        ds = open_dataset(a.dataset)
        state = torch.from_numpy(ds.episode(int(ds.episode_ids[0])).states[0].copy())
    counts = model.param_counts()
    print(f"ForwardDLO: {counts['active']:,} active parameters ({counts['total']:,} with the "
          f"training-only reconstruction head)")
    results = []
    if any(d.startswith("cpu") for d in a.device or ["cpu"]):
        print(f"CPU load average before timing: {os.getloadavg()[0]:.2f} on "
              f"{os.cpu_count()} cores (other work on the box slows the CPU numbers)")
    for dev in a.device or ["cpu"]:
        modes = [False, True] if a.tf32 and dev.startswith("cuda") else [False]
        for tf32 in modes:
            torch.backends.cuda.matmul.allow_tf32 = tf32
            r = planning_throughput(model, state, device=dev, batch=a.batch, repetitions=a.reps)
            results.append({**r.to_dict(), "tf32": tf32})
            print(r.line() + (" [TF32]" if tf32 else ""))
        torch.backends.cuda.matmul.allow_tf32 = False
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
