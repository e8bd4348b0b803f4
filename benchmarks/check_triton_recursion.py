"""Check the Triton belief recursion on a GPU against the torch loop, and time both.

    python benchmarks/check_triton_recursion.py            # needs CUDA and triton
    python benchmarks/check_triton_recursion.py --quick    # correctness only, no timing

Why: the kernels (`dlo_data.models.belief_triton`) are tested under Triton's CPU interpreter,
which neither compiles them nor runs TF32; this is the check on the card itself. At the
trainer's shape (K = 56 steps, batch 32, the ForwardDLO sizes) and at an odd one (K = 3,
B = 5), forward outputs and all gradients (dP, dG, the eight weights) are compared:
- fp32 ("ieee" dots, `allow_tf32` off): Triton against the torch loop, relative to the largest
  value of each tensor; PASS at <= 1e-4;
- tf32: both against a float64 run; PASS when Triton's error is at most 3x the torch loop's
  (or below 2e-3 of the largest value);
- each launch configuration timed (BLOCK_B 16/32, 4/8 warps), eager and replayed as a CUDA graph.
Then the time of one recursion forward + backward (one training step's worth), the torch loop
and the Triton kernels, eager and as a captured CUDA graph (what the trainer runs).
One line per check; exits 1 if any check fails, 2 without CUDA or triton.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable

import torch

from dlo_data.models.belief import BeliefRecursion

Tensors = list[torch.Tensor]
NAMES = ["hs", "qm", "qs", "z", "dP", "dG", "dW1h", "dW2", "db2", "dW3", "db3", "dWz", "dWhh",
         "dbhh"]
CONFIGS = [(16, 8), (32, 8), (16, 4), (32, 4)]  # (BLOCK_B, num_warps), the default first
DEVICE = torch.device("cuda")


def inputs(k: int, b: int, dtype: torch.dtype, seed: int = 0) -> Tensors:
    """P, G, eps and the weights of a fresh ForwardDLO (W1h, Wz as its strided column views)."""
    from dlo_data.models.forwarddlo import ForwardDLO

    torch.manual_seed(seed)
    m = ForwardDLO().to(DEVICE, dtype)
    w = m._recursion_weights()
    c = m.config
    gen = torch.Generator().manual_seed(seed)
    p = (torch.randn(k, b, c.head_width, generator=gen) * 0.7).to(DEVICE, dtype)
    g = (torch.randn(k, b, 3 * c.deter, generator=gen) * 0.7).to(DEVICE, dtype)
    eps = torch.randn(k, b, c.stoch, generator=gen).to(DEVICE, dtype)
    return [p.requires_grad_(), g.requires_grad_(), eps, *w.tensors()]


def heads(x: Tensors, seed: int = 5) -> Tensors:
    """Fixed random weights of a loss on all four outputs (nonzero gradients everywhere)."""
    p, w = x[0], x[3:]
    k, b = p.shape[:2]
    d, s = w[6].shape[1], w[5].shape[1]
    gen = torch.Generator().manual_seed(seed)
    shapes = [(k + 1, b, d), (k, b, s), (k, b, s), (k, b, s)]
    return [torch.randn(sh, generator=gen).to(p.device, p.dtype) for sh in shapes]


def run(fn: type, x: Tensors, hd: Tensors) -> Tensors:
    outs = fn.apply(x[0], x[1], x[2], 0.1, *x[3:])
    loss = sum((o * h).sum() for o, h in zip(outs, hd))
    grads = torch.autograd.grad(loss, [x[0], x[1], *x[3:]])
    return [o.detach() for o in outs] + list(grads)


def rel(a: torch.Tensor, r: torch.Tensor) -> tuple[float, float]:
    """(max abs diff, that over the reference's largest value)."""
    d = float((a.double() - r.double()).abs().max())
    return d, d / max(float(r.abs().max()), 1e-30)


def set_config(block_b: int, warps: int) -> None:
    os.environ["DLO_DATA_TRITON_BLOCK_B"] = str(block_b)
    os.environ["DLO_DATA_TRITON_WARPS"] = str(warps)


def set_tf32(on: bool) -> None:
    torch.backends.cuda.matmul.allow_tf32 = on


def check_fp32(label: str, k: int, b: int, triton_fn: type) -> bool:
    set_tf32(False)
    x = inputs(k, b, torch.float32)
    hd = heads(x)
    ref, new = run(BeliefRecursion, x, hd), run(triton_fn, x, hd)
    ok_all = True
    for name, a, r in zip(NAMES, new, ref):
        d, q = rel(a, r)
        ok = q <= 1e-4 and bool(torch.isfinite(a).all())
        ok_all &= ok
        print(f"{'PASS' if ok else 'FAIL'} fp32 {label} {name:>5}: max abs diff {d:.2e}, "
              f"rel {q:.2e} (triton vs torch loop, <= 1e-4)", flush=True)
    return ok_all


def check_tf32(label: str, k: int, b: int, triton_fn: type) -> bool:
    set_tf32(False)
    x64 = inputs(k, b, torch.float64)
    truth = run(BeliefRecursion, x64, heads(x64))
    x = inputs(k, b, torch.float32)
    hd = heads(x)
    set_tf32(True)
    try:
        ref, new = run(BeliefRecursion, x, hd), run(triton_fn, x, hd)
    finally:
        set_tf32(False)
    ok_all = True
    for name, a, r, t in zip(NAMES, new, ref, truth):
        _, q_torch = rel(r, t)
        d, q = rel(a, t)
        _, q_direct = rel(a, r)
        ok = (q <= max(3 * q_torch, 2e-3)) and bool(torch.isfinite(a).all())
        ok_all &= ok
        print(f"{'PASS' if ok else 'FAIL'} tf32 {label} {name:>5}: vs float64 max abs diff "
              f"{d:.2e}, rel {q:.2e} (torch loop tf32: {q_torch:.2e}); triton vs torch rel "
              f"{q_direct:.2e}", flush=True)
    return ok_all


def graphed(step: Callable[[], Tensors]) -> tuple[Callable[[], None], Tensors]:
    """`step` captured as a CUDA graph after warm-ups on a side stream: (replay, its outputs)."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            step()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        outs = step()
    return graph.replay, outs


def ms_per_call(fn: Callable[[], object], seconds: float = 2.0) -> float:
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
        if n % 10 == 0:
            torch.cuda.synchronize()
    torch.cuda.synchronize()
    return (time.perf_counter() - t0) / n * 1000


def check_graph(triton_fn: type, tf32: bool) -> bool:
    """The Triton path captured in a CUDA graph gives what it gives eagerly (bit for bit)."""
    set_tf32(tf32)
    try:
        x = inputs(56, 32, torch.float32)
        hd = heads(x)
        eager = run(triton_fn, x, hd)
        replay, outs = graphed(lambda: run(triton_fn, x, hd))
        replay()
        torch.cuda.synchronize()
        worst = max(rel(a, r)[0] for a, r in zip(outs, eager))
    finally:
        set_tf32(False)
    ok = worst == 0.0
    print(f"{'PASS' if ok else 'FAIL'} {'tf32' if tf32 else 'fp32'} cuda graph: replayed "
          f"forward + backward vs eager, max abs diff {worst:.2e} (== 0)", flush=True)
    return ok


def timing(triton_fn: type, tf32: bool, seconds: float) -> None:
    set_tf32(tf32)
    try:
        x = inputs(56, 32, torch.float32)
        hd = heads(x)
        prec = "tf32" if tf32 else "fp32"
        rows = [("torch loop", BeliefRecursion, None)]
        rows += [(f"triton BLOCK_B={bb} warps={w}", triton_fn, (bb, w)) for bb, w in CONFIGS]
        for label, fn, cfg in rows:
            if cfg:
                set_config(*cfg)
            try:
                eager = ms_per_call(lambda f=fn: run(f, x, hd), seconds)
                replay, _ = graphed(lambda f=fn: run(f, x, hd))
                graph = ms_per_call(replay, seconds)
            except Exception as exc:  # a configuration that cannot run is reported
                print(f"TIME {prec} {label}: failed ({type(exc).__name__}: "
                      f"{str(exc).splitlines()[0] if str(exc) else ''})", flush=True)
                continue
            print(f"TIME {prec} {label:>28}: forward + backward (K 56, batch 32) "
                  f"{eager:7.3f} ms eager, {graph:7.3f} ms as a CUDA graph", flush=True)
    finally:
        set_config(16, 8)
        set_tf32(False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="correctness only, no timing")
    ap.add_argument("--seconds", type=float, default=2.0, help="per timed variant")
    ap.add_argument("--cpu-interpreter", action="store_true",
                    help="run the small correctness checks on CPU under TRITON_INTERPRET=1 "
                         "(tests this script without a GPU; no graphs, no timing)")
    a = ap.parse_args()
    global DEVICE
    if a.cpu_interpreter:
        if os.environ.get("TRITON_INTERPRET") != "1":
            print("check_triton_recursion: --cpu-interpreter needs TRITON_INTERPRET=1",
                  file=sys.stderr)
            sys.exit(2)
        DEVICE = torch.device("cpu")
    elif not torch.cuda.is_available():
        print("check_triton_recursion: no CUDA device", file=sys.stderr)
        sys.exit(2)
    try:
        import triton

        import dlo_data.models.belief_triton  # noqa: F401  (the kernels: needs triton)
    except ImportError as exc:
        print(f"check_triton_recursion: triton does not import ({exc})", file=sys.stderr)
        sys.exit(2)
    from dlo_data.models.belief import TritonBeliefRecursion

    card = "CPU (Triton interpreter)" if a.cpu_interpreter else torch.cuda.get_device_name()
    print(f"{card}, torch {torch.__version__}, triton "
          f"{triton.__version__}", flush=True)
    fn = TritonBeliefRecursion
    checks: list[tuple[str, Callable[[], bool]]] = []
    for bb, w in CONFIGS if not a.cpu_interpreter else CONFIGS[:1]:
        label = f"K56 B32 [BLOCK_B={bb} warps={w}]"
        checks.append((label, lambda bb=bb, w=w, label=label: (
            set_config(bb, w), check_fp32(label, 56, 32, fn))[1]))
    checks += [("fp32 K3 B5", lambda: (set_config(16, 8), check_fp32("K3 B5", 3, 5, fn))[1]),
               ("tf32 K56 B32", lambda: check_tf32("K56 B32", 56, 32, fn)),
               ("tf32 K3 B5", lambda: check_tf32("K3 B5", 3, 5, fn))]
    if a.cpu_interpreter:  # this script's own test: small shapes, no graphs, no timing
        checks = [c for c in checks if "K3" in c[0]]
    else:
        checks += [("fp32 cuda graph", lambda: check_graph(fn, False)),
                   ("tf32 cuda graph", lambda: check_graph(fn, True))]
    ok = True
    for label, check in checks:
        t0 = time.perf_counter()
        try:
            passed = check()
        except Exception as exc:  # a kernel that fails to compile or launch is a FAIL line
            passed = False
            print(f"FAIL {label}: {type(exc).__name__}: "
                  f"{str(exc).splitlines()[0] if str(exc) else ''}", flush=True)
        ok &= passed
        print(f"     ({label}: {time.perf_counter() - t0:.1f} s incl. compile)", flush=True)
    set_config(16, 8)
    if not a.quick and not a.cpu_interpreter:
        timing(TritonBeliefRecursion, False, a.seconds)
        timing(TritonBeliefRecursion, True, a.seconds)
    print("ALL PASS" if ok else "SOME CHECKS FAILED", flush=True)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
