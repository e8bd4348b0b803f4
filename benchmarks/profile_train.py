"""Where a ForwardDLO training step's GPU time goes: kernels by total time, and launches.

    python benchmarks/profile_train.py --device cuda [--precision tf32] [--steps 10] \
        [--recursion auto|torch|triton]

Profiles the trainer's step (batch 32, whole-episode windows of 56; the belief recursion as the
trainer picks it, or forced: "torch" the loop with its hand-written backward, "triton" the two
persistent kernels of `dlo_data.models.belief_triton`) eagerly under torch.profiler and
prints, per step, the number of kernels launched, the sum of their GPU times, and the 20
kernels that take the most. The CUDA-graph step runs the same kernels without the host's
launch gaps, so "kernel time per step" is what a graph replay can at best come down to; the
rest of a replay's wall time is the per-kernel latency of the many small kernels.
"""

from __future__ import annotations

import argparse
import collections
import os

import torch
from torch.profiler import ProfilerActivity, profile
from train_throughput import batch, build, timed  # benchmarks/ is on sys.path

from dlo_data.models.belief import TRITON_ENV
from dlo_data.models.train_step import PRECISIONS

RECURSION_ENV = {"auto": None, "torch": "0", "triton": "1"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--precision", default="fp32", choices=list(PRECISIONS))
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--top", type=int, default=20)
    p.add_argument("--recursion", default="auto", choices=list(RECURSION_ENV),
                   help="auto: as the trainer picks (Triton on CUDA where it imports and passes "
                        "its self-test); torch or triton: forced")
    a = p.parse_args()
    if RECURSION_ENV[a.recursion] is not None:
        os.environ[TRITON_ENV] = RECURSION_ENV[a.recursion]
    device = torch.device(a.device)
    x = batch(device, 32, 56)
    step = build("eager", device, 32, a.precision)
    for _ in range(3):
        step(x, 1.0)
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(a.steps):
            step(x, 1.0)
        torch.cuda.synchronize()
    by_name: dict[str, list[float]] = collections.defaultdict(list)
    for ev in prof.events():
        if ev.device_type == torch.autograd.DeviceType.CUDA:
            by_name[ev.name].append(ev.device_time_total if hasattr(ev, "device_time_total")
                                    else ev.cuda_time_total)
    total = sum(sum(v) for v in by_name.values()) / a.steps
    count = sum(len(v) for v in by_name.values()) / a.steps
    graph = build("cuda graph", device, 32, a.precision)
    sps, _ = timed(lambda: graph(x, 1.0), device, 5.0)
    print(f"{torch.cuda.get_device_name(device)}, precision {a.precision}, recursion "
          f"{a.recursion}: {count:.0f} kernels "
          f"a step, kernel time {total / 1000:.2f} ms a step; graph replay {1000 / sps:.2f} ms "
          f"a step ({sps:.1f} steps/s): {(1000 / sps - total / 1000) * 1000 / count:.2f} us "
          "a kernel beyond its own time")
    rows = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[: a.top]
    for name, times in rows:
        share = sum(times) / a.steps / total
        print(f"{share:6.1%} {sum(times) / a.steps / 1000:7.3f} ms {len(times) / a.steps:6.0f}x "
              f"{name[:110]}")


if __name__ == "__main__":
    main()
