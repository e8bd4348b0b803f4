"""ForwardDLO trainer throughput at the paper's settings, and what the paper's regime would take.

    python benchmarks/train_throughput.py                    # CPU, eager
    python benchmarks/train_throughput.py --device cuda      # eager and whole-step CUDA graph

Paper settings (Sec. V): batch 32, whole-episode windows (56 transitions of the forwarddlo
recipe), Adam 5e-4, gradient-norm clip 100 (ours). The batches are synthetic ropes of the right
shapes (the step's cost does not depend on the values). Prints steps/s, transitions/s and the
projected wall time of the paper's regime: 200 epochs over the training share (85 %) of 43,200
episodes = 229,500 steps. On a GPU the step is a chain of small kernels (the belief recursion
runs 56 steps one after the other), so launch overhead, not arithmetic, sets the pace; the CUDA
graph variant captures one whole training step (forward, backward, clip, Adam with
`capturable=True`) and replays it, which removes that overhead. It is measured here first; the
trainer adopts it only where it pays.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from dlo_data.models.forwarddlo import ForwardDLO, Normalization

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


def eager(model: ForwardDLO, opt: torch.optim.Optimizer, x: dict[str, torch.Tensor],
          beta: float) -> None:
    loss, _, _ = model.loss(x["states"], x["active"], x["index"], x["delta"], beta,
                            mask=x["mask"])
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 100.0)
    opt.step()


def graphed(model: ForwardDLO, x: dict[str, torch.Tensor]):  # noqa: ANN201 - a replay closure
    """One whole training step captured as a CUDA graph; returns (replay, static inputs)."""
    opt = torch.optim.Adam(model.parameters(), lr=5e-4, capturable=True)
    static = {k: v.clone() for k, v in x.items()}
    beta = torch.ones((), device=x["states"].device)
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):  # warm-up on a side stream, as capture requires
        for _ in range(3):
            eager(model, opt, static, beta)  # type: ignore[arg-type]
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    opt.zero_grad(set_to_none=True)
    with torch.cuda.graph(graph):
        loss, _, _ = model.loss(static["states"], static["active"], static["index"],
                                static["delta"], beta, mask=static["mask"])  # type: ignore
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 100.0)
        opt.step()
    return graph.replay, static


def timed(step, device: torch.device, seconds: float) -> tuple[float, int]:  # noqa: ANN001
    for _ in range(3):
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
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    device = torch.device(a.device)
    x = batch(device, a.batch, a.window)
    rows = []
    variants = ["eager"] + (["cuda graph"] if device.type == "cuda" else [])
    for name in variants:
        torch.manual_seed(0)
        model = ForwardDLO().to(device)
        model.set_normalization(Normalization([0.35, 0.0, 0.005], 0.2, 0.005))
        model.train()
        try:
            if name == "eager":
                opt = torch.optim.Adam(model.parameters(), lr=5e-4)
                sps, n = timed(lambda m=model, o=opt: eager(m, o, x, 1.0), device, a.seconds)
            else:
                replay, _ = graphed(model, x)
                sps, n = timed(replay, device, a.seconds)
        except Exception as exc:  # a variant that cannot run here is reported, not fatal
            print(f"{name}: failed ({type(exc).__name__}: {exc})")
            continue
        row = {"device": str(device), "variant": name, "batch": a.batch, "window": a.window,
               "steps": n, "steps_per_s": sps, "transitions_per_s": sps * a.batch * a.window,
               "paper_regime_h": PAPER_STEPS / sps / 3600}
        rows.append(row)
        print(f"{name:>10} on {device}: {sps:8.1f} steps/s, {row['transitions_per_s']:10,.0f} "
              f"transitions/s; the paper's regime ({PAPER_STEPS:,.0f} steps) takes "
              f"{row['paper_regime_h']:.2f} h", flush=True)
    if len(rows) == 2:
        print(f"cuda graph / eager: {rows[1]['steps_per_s'] / rows[0]['steps_per_s']:.2f}x")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
