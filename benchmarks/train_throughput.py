"""ForwardDLO trainer throughput at the paper's settings, and what the paper's regime would take.

    python benchmarks/train_throughput.py                    # CPU, eager
    python benchmarks/train_throughput.py --device cuda --json out.json   # + CUDA graph, Triton
    python benchmarks/train_throughput.py --device cuda --precision tf32 \
        --variants eager "cuda graph" "cuda graph, triton recursion"

Paper settings (Sec. V): batch 32, whole-episode windows (56 transitions of the forwarddlo
recipe), Adam 5e-4, gradient-norm clip 100 (ours). The batches are synthetic ropes of the right
shapes (the step's cost does not depend on the values). Prints steps/s, transitions/s and the
projected wall time of the paper's regime: 200 epochs over the training share (85 %) of 43,200
episodes = 229,500 steps. On a GPU the step is a chain of small kernels (the belief recursion
runs 56 steps one after the other), so launch overhead, not arithmetic, sets the pace. Five
variants, each trained from seed 0:
- "eager, autograd loop": the belief recursion as a plain loop autograd differentiates (the
  reference: every weight gradient per step, accumulated);
- "eager": the trainer's recursion with its hand-written backward (`dlo_data.models.belief`:
  weight gradients as one matmul over all steps);
- "cuda graph": that step captured whole (forward, backward, clip, Adam with
  `capturable=True`) and replayed (`dlo_data.models.train_step`);
- "eager, triton recursion" and "cuda graph, triton recursion": the same with the recursion's
  forward and backward loops as two persistent Triton kernels (`dlo_data.models.belief_triton`,
  the trainer's default on CUDA where triton imports); the three before force the torch loop.
Each prints its first steps' losses against the first variant's (same seed, same batches: they
agree to float rounding when the variants train alike).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path

import torch
from _provenance import stamp  # benchmarks/ is on sys.path

from dlo_data.models.belief import TRITON_ENV
from dlo_data.models.forwarddlo import ForwardDLO, Normalization
from dlo_data.models.train_step import PRECISIONS, TrainStep, make_optimizer

PAPER_STEPS = 200 * (43_200 * 0.85) / 32


def batch(device: torch.device, b: int, k: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    walk = torch.cumsum(torch.randn(b, k + 1, 70, 3, generator=g) * 0.002, 1)
    line = torch.stack([torch.arange(70) * 0.01, torch.zeros(70), torch.full((70,), 0.005)], -1)
    states = (line + walk * torch.tensor([1.0, 1.0, 0.0])).float()
    active = torch.rand(b, k, 2, generator=g) < 0.6
    index = torch.randint(0, 70, (b, k, 2), generator=g)
    delta = (torch.rand(b, k, 2, 2, generator=g) - 0.5) * 0.2
    mask = torch.ones(b, k, dtype=torch.bool)
    return {n: v.to(device) for n, v in dict(states=states, active=active, index=index,
                                              delta=delta, mask=mask).items()}


VARIANTS = {  # name -> (belief recursion: the autograd loop?, step mode, DLO_DATA_TRITON_RECURSION)
    "eager, autograd loop": (True, "eager", "0"),
    "eager": (False, "eager", "0"),
    "cuda graph": (False, "graph", "0"),
    "eager, triton recursion": (False, "eager", "1"),
    "cuda graph, triton recursion": (False, "graph", "1"),
}


@contextlib.contextmanager
def recursion_env(name: str) -> Iterator[None]:
    """The variant's belief recursion: the torch loop ("0") or the Triton kernels ("1", an
    error where they cannot run), whatever the caller's environment says."""
    saved = os.environ.get(TRITON_ENV)
    os.environ[TRITON_ENV] = VARIANTS[name][2]
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(TRITON_ENV, None)
        else:
            os.environ[TRITON_ENV] = saved


def build(name: str, device: torch.device, batch_size: int, precision: str = "fp32"
          ) -> TrainStep:
    reference, mode, _ = VARIANTS[name]
    torch.manual_seed(0)
    model = ForwardDLO().to(device)
    model.set_normalization(Normalization([0.35, 0.0, 0.005], 0.2, 0.005))
    model.reference_recursion = reference
    model.train()
    return TrainStep(model, make_optimizer(model, 5e-4, mode), 100.0, mode,  # type: ignore[arg-type]
                     batch_size, precision)  # type: ignore[arg-type]


def first_losses(name: str, device: torch.device, xs: list[dict[str, torch.Tensor]],
                 precision: str = "fp32") -> list[float]:
    """The losses of the first steps from seed 0 on fixed batches: equal across variants up to
    float rounding when they train the same model the same way."""
    step = build(name, device, xs[0]["states"].shape[0], precision)
    torch.manual_seed(1)
    if device.type == "cuda":
        torch.cuda.manual_seed(1)
    return [float(step(x, 0.5)["loss"]) for x in xs]


def gradient_check(device: torch.device) -> float:
    """Largest relative gradient difference, float64, between the hand-written backward of the
    belief recursion (on CUDA through ATen's fused GRU cell) and autograd through the loop."""
    x = {k: v.double() if v.is_floating_point() else v for k, v in batch(device, 4, 12).items()}
    torch.manual_seed(0)
    model = ForwardDLO().to(device).double()
    grads = []
    for reference in (True, False):
        model.reference_recursion = reference
        model.zero_grad()
        torch.manual_seed(1)
        if device.type == "cuda":
            torch.cuda.manual_seed(1)
        model.loss(x["states"], x["active"], x["index"], x["delta"], 0.7, mask=x["mask"])[0] \
            .backward()
        grads.append([q.grad.clone() for q in model.parameters()])
    return max(float((a - b).abs().max() / a.abs().max().clamp(min=1e-30))
               for a, b in zip(*grads))


def timed(step, device: torch.device, seconds: float) -> tuple[float, int]:  # noqa: ANN001
    for _ in range(5):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
        if device.type == "cuda" and n % 20 == 0:
            torch.cuda.synchronize()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return n / (time.perf_counter() - t0), n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--window", type=int, default=56, help="transitions per whole episode")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--variants", nargs="+", default=None, choices=list(VARIANTS),
                   help="default: all that run on the device")
    p.add_argument("--check-steps", type=int, default=8,
                   help="first steps whose losses are compared across variants")
    p.add_argument("--precision", nargs="+", default=["fp32"], choices=list(PRECISIONS),
                   help="fp32 (exact), tf32 (TF32 matmuls), bf16 (autocast heads and decoder); "
                        "several: each variant at each, compared with the first")
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    device = torch.device(a.device)
    names = a.variants or [n for n, (_, m, tr) in VARIANTS.items()
                           if (m != "graph" and tr == "0") or device.type == "cuda"]
    x = batch(device, a.batch, a.window)
    xs = [batch(device, a.batch, a.window, seed=i) for i in range(a.check_steps)]
    meta = stamp(str(device))
    card, commit = meta["card"], meta["commit"]
    print(f"{card}, batch {a.batch}, window {a.window}, commit {commit}",
          flush=True)
    print(f"gradient check (float64, fused backward vs autograd loop): max rel diff "
          f"{gradient_check(device):.1e}", flush=True)
    rows, ref_losses = [], None
    runs = [(n, pr) for pr in a.precision for n in names
            if pr == a.precision[0] or VARIANTS[n][1] != "eager" or n == "eager"]
    for name, precision in runs:
        label = f"{name} [{precision}]"
        try:
            with recursion_env(name):
                losses = first_losses(name, device, xs, precision)
                step = build(name, device, a.batch, precision)
                sps, n = timed(lambda s=step: s(x, 1.0), device, a.seconds)
        except Exception as exc:  # a variant that cannot run here is reported, not fatal
            print(f"{label}: failed ({type(exc).__name__}: {exc})", flush=True)
            continue
        ref_losses = ref_losses or losses
        rel = max(abs(u - v) / max(abs(v), 1e-12) for u, v in zip(losses, ref_losses))
        row = {**meta, "device": str(device),
               "variant": name, "recursion": "triton" if VARIANTS[name][2] == "1" else "torch",
               "precision": precision, "batch": a.batch, "window": a.window,
               "steps": n, "steps_per_s": sps, "transitions_per_s": sps * a.batch * a.window,
               "paper_regime_h": PAPER_STEPS / sps / 3600, "first_losses": losses,
               "max_rel_loss_diff_vs_first": rel}
        rows.append(row)
        print(f"{label:>29} on {device}: {sps:7.1f} steps/s, "
              f"{row['transitions_per_s']:9,.0f} tr/s; paper regime "
              f"({PAPER_STEPS:,.0f} steps) {row['paper_regime_h']:.2f} h; first {len(losses)} "
              f"losses vs {runs[0][0]} [{runs[0][1]}]: max rel diff {rel:.1e}", flush=True)
        if a.json:  # as it goes: a run cut short keeps what it measured
            a.json.write_text(json.dumps(rows, indent=2))
    if len(rows) >= 2:
        print(f"{rows[-1]['variant']} / {rows[0]['variant']}: "
              f"{rows[-1]['steps_per_s'] / rows[0]['steps_per_s']:.2f}x")


if __name__ == "__main__":
    main()
