"""Planning throughput as in the paper's Fig. 5A: candidate actions per 30 Hz control period.

A random-shooting planner with horizon 1 evaluates a batch of candidate actions from the current
rope state and belief. We time one batched model step (ground on the state, advance, read out)
for 4,225 candidates, 30 timed repetitions after warm-up, and convert the mean time into how
many candidates fit into 1/30 s. Weights do not change the cost, so an untrained model times the
same as a trained one.
"""

from __future__ import annotations

import platform
import statistics
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from dlo_data.models.forwarddlo import ForwardDLO

BATCH = 4225
REPETITIONS = 30
PERIOD_S = 1.0 / 30.0


@dataclass
class Throughput:
    device: str
    batch: int
    repetitions: int
    mean_ms: float
    std_ms: float
    min_ms: float
    candidates_per_period: float
    threads: int

    def line(self) -> str:
        return (f"{self.device}: batch {self.batch} x {self.repetitions} reps, "
                f"{self.mean_ms:.2f} +/- {self.std_ms:.2f} ms per call -> "
                f"{self.candidates_per_period:,.0f} candidates per 1/30 s")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def candidate_actions(
    batch: int, n_segments: int = 70, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random candidates drawn by the generator's own action law (40/40/20, 5-30 mm, gap >= 10)."""
    from dlo_data.actions import ActionLaw, sample_actions

    a = sample_actions(np.random.default_rng(seed), batch, ActionLaw(), n_segments)
    return (torch.from_numpy(a.active), torch.from_numpy(a.index.astype(np.int64)),
            torch.from_numpy(a.delta))


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU {platform.processor() or platform.machine()} ({torch.get_num_threads()} threads)"


@torch.inference_mode()
def planning_throughput(
    model: ForwardDLO,
    state: torch.Tensor,
    *,
    device: str | torch.device = "cpu",
    batch: int = BATCH,
    repetitions: int = REPETITIONS,
    warmup: int = 5,
) -> Throughput:
    """Time `batch` one-step candidate evaluations from `state` (N, 3); see module docstring."""
    dev = torch.device(device)
    model = model.to(dev).eval()
    active, index, delta = (t.to(dev) for t in candidate_actions(batch, model.config.n_segments))
    s = state.to(dev, torch.float32).expand(batch, *state.shape).contiguous()
    h = model.initial(batch, dev)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    for _ in range(warmup):
        model.step(h, s, active, index, delta)
    sync()
    times = []
    for _ in range(repetitions):
        t0 = time.perf_counter()
        model.step(h, s, active, index, delta)
        sync()
        times.append(time.perf_counter() - t0)
    mean = statistics.fmean(times)
    return Throughput(
        device=device_name(dev), batch=batch, repetitions=repetitions, mean_ms=1000 * mean,
        std_ms=1000 * (statistics.stdev(times) if len(times) > 1 else 0.0),
        min_ms=1000 * min(times), candidates_per_period=batch * PERIOD_S / mean,
        threads=torch.get_num_threads(),
    )


def straight_rope(n_segments: int = 70, segment: float = 0.01) -> torch.Tensor:
    """A straight rope on the table, centred: the state when no dataset is given."""
    x = (torch.arange(n_segments, dtype=torch.float32) - (n_segments - 1) / 2) * segment
    return torch.stack([x, torch.zeros_like(x), torch.full_like(x, 0.005)], -1)
