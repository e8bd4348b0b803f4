"""The teacher-forced belief recursion of ForwardDLO, with a hand-written backward pass.

Why: on a GPU a training step is ~56 tiny steps of this recursion one after the other, so the
number of kernels, not arithmetic, sets the pace (19.7 steps/s eager on an H100, 2026-12-22).
Autograd through the plain loop launches, per step and per weight, a weight-gradient matmul and
an accumulation add, and per-step slicing of the precomputed inputs scatters gradients into
full-size zero tensors. `BeliefRecursion` keeps only what must be sequential inside the loop
(the matmuls that carry the gradient back through h, and the elementwise derivatives) and
computes every weight gradient afterwards as one matmul over all K x B rows. The function is
the same as `reference_recursion` (the loop autograd differentiates, kept as the reference the
tests and `benchmarks/train_throughput.py` compare against); only float rounding differs.

What is inside one step t (time-major tensors, h_0 = 0):

    a1 = P[t] + h W1h^T,  e1 = elu(a1),  e2 = elu(e1 W2^T + b2),  o = e2 W3^T + b3
    qm, r = split(o),  qs = softplus(r) + min_std,  z = qm + qs * eps[t]
    gi = G[t] + z Wz^T,  gh = h Whh^T + bhh,  h' = GRU gates(gi, gh, h)

P (the state's part of the posterior's first layer, plus its bias) and G (the action's part of
the GRU input gates, plus b_ih) depend on the data only, so the caller computes them for all t
in one batched call each, outside the loop; their gradients come back as dP and dG.
No host synchronisation anywhere: the step can be captured in a CUDA graph.
"""

from __future__ import annotations

import functools
import os
import warnings
from dataclasses import dataclass
from typing import Any

import torch
from torch.nn import functional as F


@dataclass(frozen=True)
class RecursionWeights:
    """The parameters the recursion uses inside its loop (views of the model's own)."""

    w1h: torch.Tensor  # (H1, D): the belief's columns of the posterior's first layer
    w2: torch.Tensor  # (H1, H1)
    b2: torch.Tensor  # (H1,)
    w3: torch.Tensor  # (2S, H1)
    b3: torch.Tensor  # (2S,)
    wz: torch.Tensor  # (3D, S): the latent's columns of the GRU's input weights
    whh: torch.Tensor  # (3D, D)
    bhh: torch.Tensor  # (3D,)

    def tensors(self) -> tuple[torch.Tensor, ...]:
        return (self.w1h, self.w2, self.b2, self.w3, self.b3, self.wz, self.whh, self.bhh)


def _gru_gates(gi: torch.Tensor, gh: torch.Tensor, h: torch.Tensor
               ) -> tuple[torch.Tensor, ...]:
    """PyTorch's GRUCell from precomputed gates: (h', r, u, n, gh_n)."""
    i_r, i_u, i_n = gi.chunk(3, -1)
    h_r, h_u, h_n = gh.chunk(3, -1)
    r = torch.sigmoid(i_r + h_r)
    u = torch.sigmoid(i_u + h_u)
    n = torch.tanh(i_n + r * h_n)
    return n + u * (h - n), r, u, n, h_n


_ATEN = torch.ops.aten


def _use_fused_gru(x: torch.Tensor) -> bool:
    """ATen's fused GRU cell (one kernel forward, one backward; what nn.GRUCell runs on CUDA)
    exists for CUDA tensors only; `DLO_DATA_FUSED_GRU=0` takes the elementwise path there too."""
    return (x.is_cuda and hasattr(_ATEN, "_thnn_fused_gru_cell")
            and os.environ.get("DLO_DATA_FUSED_GRU", "1") != "0")


def reference_recursion(
    p: torch.Tensor, g: torch.Tensor, eps: torch.Tensor, w: RecursionWeights, min_std: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The recursion as a plain autograd loop: (hs (K+1, B, D), qm, qs, z (K, B, S))."""
    k, b = p.shape[:2]
    d = w.whh.shape[1]
    s = w.wz.shape[1]
    h = p.new_zeros(b, d)
    hs, qms, qss, zs = [h], [], [], []
    for t in range(k):
        e1 = F.elu(p[t] + h @ w.w1h.t())
        e2 = F.elu(F.linear(e1, w.w2, w.b2))
        o = F.linear(e2, w.w3, w.b3)
        qm, raw = o[:, :s], o[:, s:]
        qs = F.softplus(raw) + min_std
        z = qm + qs * eps[t]
        h, *_ = _gru_gates(g[t] + z @ w.wz.t(), F.linear(h, w.whh, w.bhh), h)
        hs.append(h)
        qms.append(qm)
        qss.append(qs)
        zs.append(z)
    return torch.stack(hs), torch.stack(qms), torch.stack(qss), torch.stack(zs)


class BeliefRecursion(torch.autograd.Function):
    """`reference_recursion` with the backward pass written out (see the module docstring)."""

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)  # fp32 under autocast
    def forward(ctx: Any, p: torch.Tensor, g: torch.Tensor, eps: torch.Tensor,
                min_std: float, *weights: torch.Tensor) -> tuple[torch.Tensor, ...]:
        w1h, w2, b2, w3, b3, wz, whh, bhh = weights
        k, b = p.shape[:2]
        d, s = whh.shape[1], wz.shape[1]
        fused = _use_fused_gru(p)
        h = p.new_zeros(b, d)
        hs, e1s, e2s, raws, qms, qss, zs, gates = [h], [], [], [], [], [], [], []
        w1h_t, w2_t, w3_t, wz_t, whh_t = w1h.t(), w2.t(), w3.t(), wz.t(), whh.t()
        for t in range(k):
            e1 = F.elu(torch.addmm(p[t], h, w1h_t))
            e2 = F.elu(torch.addmm(b2, e1, w2_t))
            o = torch.addmm(b3, e2, w3_t)
            qm, raw = o[:, :s], o[:, s:]
            qs = F.softplus(raw).add_(min_std)
            z = torch.addcmul(qm, qs, eps[t])
            gi = torch.addmm(g[t], z, wz_t)
            gh = torch.addmm(bhh, h, whh_t)
            if fused:
                h, work = _ATEN._thnn_fused_gru_cell(gi, gh, h)
                gates.append(work)
            else:
                h, r, u, n, h_n = _gru_gates(gi, gh, h)
                gates.append((r, u, n, h_n))
            hs.append(h)
            e1s.append(e1)
            e2s.append(e2)
            raws.append(raw)
            qms.append(qm)
            qss.append(qs)
            zs.append(z)
        hs_t = torch.stack(hs)
        z_t = torch.stack(zs)
        ctx.fused, ctx.gates = fused, gates
        ctx.save_for_backward(hs_t, torch.stack(e1s), torch.stack(e2s), torch.stack(raws), z_t,
                              eps, *weights)
        return hs_t, torch.stack(qms), torch.stack(qss), z_t

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx: Any, d_hs: torch.Tensor | None, d_qm: torch.Tensor | None,
                 d_qs: torch.Tensor | None, d_z: torch.Tensor | None
                 ) -> tuple[torch.Tensor | None, ...]:
        hs, e1s, e2s, raws, zs, eps, *weights = ctx.saved_tensors
        w1h, w2, b2, w3, b3, wz, whh, bhh = weights
        k, b = hs.shape[0] - 1, hs.shape[1]
        s = wz.shape[1]
        d_hs = torch.zeros_like(hs) if d_hs is None else d_hs
        d_qm = torch.zeros_like(zs) if d_qm is None else d_qm
        d_qs = torch.zeros_like(zs) if d_qs is None else d_qs
        d_z = torch.zeros_like(zs) if d_z is None else d_z
        dh = d_hs[k].clone()
        da1s: list[torch.Tensor] = [None] * k  # type: ignore[list-item]
        da2s: list[torch.Tensor] = [None] * k  # type: ignore[list-item]
        dos: list[torch.Tensor] = [None] * k  # type: ignore[list-item]
        dgis: list[torch.Tensor] = [None] * k  # type: ignore[list-item]
        dghs: list[torch.Tensor] = [None] * k  # type: ignore[list-item]
        for t in range(k - 1, -1, -1):
            if ctx.fused:
                dgi, dgh, dh_direct, _, _ = _ATEN._thnn_fused_gru_cell_backward(
                    dh, ctx.gates[t], False)
            else:
                r, u, n, h_n = ctx.gates[t]
                dn = dh * (1 - u)
                dan = dn * (1 - n * n)
                dar = dan * h_n * r * (1 - r)
                dau = dh * (hs[t] - n) * u * (1 - u)
                dgi = torch.cat([dar, dau, dan], -1)
                dgh = torch.cat([dar, dau, dan * r], -1)
                dh_direct = dh * u
            dzt = torch.addmm(d_z[t], dgi, wz)
            do = torch.empty(b, 2 * s, dtype=dh.dtype, device=dh.device)
            torch.add(dzt, d_qm[t], out=do[:, :s])
            torch.ops.aten.softplus_backward.grad_input(
                torch.addcmul(d_qs[t], dzt, eps[t]), raws[t], 1.0, 20.0, grad_input=do[:, s:])
            da2 = torch.ops.aten.elu_backward(do @ w3, 1.0, 1.0, 1.0, True, e2s[t])
            da1 = torch.ops.aten.elu_backward(da2 @ w2, 1.0, 1.0, 1.0, True, e1s[t])
            dh = torch.addmm(dh_direct, dgh, whh).addmm_(da1, w1h).add_(d_hs[t])
            da1s[t], da2s[t], dos[t], dgis[t], dghs[t] = da1, da2, do, dgi, dgh
        da1_all, dgi_all = torch.stack(da1s), torch.stack(dgis)
        grads = _weight_grads(da1_all, torch.stack(da2s), torch.stack(dos), dgi_all,
                              torch.stack(dghs), hs, e1s, e2s, zs, ctx.needs_input_grad[4:])
        return (da1_all, dgi_all, None, None, *grads)


def _weight_grads(da1: torch.Tensor, da2: torch.Tensor, do: torch.Tensor, dgi: torch.Tensor,
                  dgh: torch.Tensor, hs: torch.Tensor, e1s: torch.Tensor, e2s: torch.Tensor,
                  zs: torch.Tensor, needs: tuple[bool, ...]
                  ) -> tuple[torch.Tensor | None, ...]:
    """Every weight gradient at once, one matmul over all K x B rows each, from the per-step
    gradients (K, B, ...) the backward loop left (shared by the torch and the Triton loop)."""
    k, b, d = hs.shape[0] - 1, hs.shape[1], hs.shape[2]
    s = zs.shape[-1]
    da1_all = da1.reshape(k * b, -1)
    da2_all = da2.reshape(k * b, -1)
    do_all = do.reshape(k * b, -1)
    dgh_all = dgh.reshape(k * b, -1)
    h_in = hs[:k].reshape(k * b, d)
    grads = (
        da1_all.t() @ h_in,
        da2_all.t() @ e1s.reshape(k * b, -1), da2_all.sum(0),
        do_all.t() @ e2s.reshape(k * b, -1), do_all.sum(0),
        dgi.reshape(k * b, -1).t() @ zs.reshape(k * b, s),
        dgh_all.t() @ h_in, dgh_all.sum(0),
    )
    return tuple(gr if need else None for gr, need in zip(grads, needs))


def _grad_or_zeros(x: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(like) if x is None else x.contiguous()


class TritonBeliefRecursion(torch.autograd.Function):
    """`BeliefRecursion` with both loops as the persistent Triton kernels of
    `dlo_data.models.belief_triton` (same inputs, outputs and gradients; needs triton)."""

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx: Any, p: torch.Tensor, g: torch.Tensor, eps: torch.Tensor,
                min_std: float, *weights: torch.Tensor) -> tuple[torch.Tensor, ...]:
        tk = _triton_module()
        if tk is None:
            raise RuntimeError("the Triton belief recursion needs triton, which does not import")
        prec = tk.precision() if p.is_cuda else "ieee"
        weights = tk.kernel_weights(weights)
        hs, e1, e2, raw, qm, qs, z, *gates = tk.forward_kernel(p, g, eps, min_std, weights, prec)
        ctx.prec = prec
        ctx.save_for_backward(hs, e1, e2, raw, z, eps, *gates, *weights)
        return hs, qm, qs, z

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx: Any, d_hs: torch.Tensor | None, d_qm: torch.Tensor | None,
                 d_qs: torch.Tensor | None, d_z: torch.Tensor | None
                 ) -> tuple[torch.Tensor | None, ...]:
        hs, e1, e2, raw, z, eps, gr, gu, gn, ghn, *weights = ctx.saved_tensors
        d_hs, d_qm, d_qs, d_z = (_grad_or_zeros(gr_, like) for gr_, like in
                                 ((d_hs, hs), (d_qm, z), (d_qs, z), (d_z, z)))
        da1, da2, do, dgi, dgh = _triton_module().backward_kernel(
            d_hs, d_qm, d_qs, d_z, eps, (hs, e1, e2, raw, gr, gu, gn, ghn), tuple(weights),
            ctx.prec)
        grads = _weight_grads(da1, da2, do, dgi, dgh, hs, e1, e2, z, ctx.needs_input_grad[4:])
        return (da1, dgi, None, None, *grads)


_VERIFIED: dict[tuple[Any, ...], str | None] = {}
SELF_TEST_TOL = {"ieee": 1e-4, "tf32": 3e-2}


def triton_self_test(p: torch.Tensor, weights: tuple[torch.Tensor, ...], min_std: float
                     ) -> str | None:
    """None if the kernels, compiled for this device, precision and these weight shapes, give
    the torch loop's outputs and gradients on a small case (K = 3, B = 5 or 16, as p's);
    else why not. Cached per (device, precision, shapes). Why: where the trainer picks Triton by
    itself, a kernel that fails to compile or computes wrongly on some GPU or Triton version
    falls back to the torch loop with a warning instead of training a wrong model. Runs outside
    CUDA-graph capture only (it synchronises); its noise comes from its own generator, so the
    caller's random stream is untouched."""
    tk = _triton_module()
    prec = tk.precision() if p.is_cuda else "ieee"
    k, b = p.shape[:2]
    key = (p.device, prec, tk.launch_config(), tuple((tuple(w.shape), w.stride()) for w in weights),
           k == 1, k % 16 == 0, b == 1, b % 16 == 0)
    if key in _VERIFIED:
        return _VERIFIED[key]
    if p.is_cuda and torch.cuda.is_current_stream_capturing():
        return "not checked yet (first use inside a CUDA-graph capture)"
    try:
        err = _compare(p, weights, min_std, SELF_TEST_TOL[prec])
    except Exception as exc:  # a compile or launch failure is the answer, not a crash
        err = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    _VERIFIED[key] = err
    return err


def _compare(p: torch.Tensor, weights: tuple[torch.Tensor, ...], min_std: float, tol: float
             ) -> str | None:
    gen = torch.Generator().manual_seed(0)
    # Triton compiles integers divisible by 16 (and 1) apart: test the kernels the real call runs
    k0, b0 = p.shape[:2]
    k = 1 if k0 == 1 else 16 if k0 % 16 == 0 else 3
    b = 1 if b0 == 1 else 16 if b0 % 16 == 0 else 5
    d, h1, s = weights[6].shape[1], weights[1].shape[0], weights[5].shape[1]

    def rnd(*shape: int) -> torch.Tensor:
        return (torch.randn(*shape, generator=gen) * 0.7).to(p.device)

    ws = [w.detach().requires_grad_() for w in weights]  # same strides as the real call
    xs = [rnd(k, b, h1).requires_grad_(), rnd(k, b, 3 * d).requires_grad_()]
    eps = rnd(k, b, s)
    heads = [rnd(k + 1, b, d), rnd(k, b, s), rnd(k, b, s), rnd(k, b, s)]
    results = []
    with torch.enable_grad(), torch.autocast(p.device.type, enabled=False):
        for fn in (BeliefRecursion, TritonBeliefRecursion):
            outs = fn.apply(xs[0], xs[1], eps, min_std, *ws)
            loss = sum((o * hd).sum() for o, hd in zip(outs, heads))
            grads = torch.autograd.grad(loss, [*xs, *ws])
            results.append([o.detach() for o in outs] + list(grads))
    worst = max(float((a - r).abs().max()) / max(float(r.abs().max()), 1e-30)
                for a, r in zip(*results[::-1]))
    if not worst <= tol:  # NaN fails too
        return f"differs from the torch loop by {worst:.1e} of the largest value (> {tol:.0e})"
    return None


TRITON_ENV = "DLO_DATA_TRITON_RECURSION"
_WARNED: set[str] = set()


@functools.cache
def _triton_module() -> Any:
    """`dlo_data.models.belief_triton`, or None where triton does not import."""
    try:
        import dlo_data.models.belief_triton as belief_triton
    except (ImportError, RuntimeError, OSError):
        return None
    return belief_triton


def use_triton(p: torch.Tensor, tensors: tuple[torch.Tensor, ...], min_std: float = 0.1
               ) -> bool:
    """Whether `belief_recursion` runs the Triton loops (`dlo_data.models.belief_triton`).

    Env DLO_DATA_TRITON_RECURSION: unset or "0": never (the default: on an H100 the Triton
    loops made a graphed training step only 1.04x faster, 159.0 against 152.7 steps/s,
    2026-12-22, while their compile and first-use check add tens of seconds to every training
    process, docs/models.md); "auto": yes for float32 CUDA tensors (or CUDA under autocast,
    which casts the recursion to float32) where triton imports and the kernels pass
    `triton_self_test` (else a warning and the torch loop); "1": always, no self-test, an error
    where impossible; "interpret": as "1" but CPU tensors allowed too, for tests under Triton's
    CPU interpreter (TRITON_INTERPRET=1).
    """
    mode = os.environ.get(TRITON_ENV, "0")
    if mode not in ("auto", "1", "interpret"):
        return False
    forced = mode in ("1", "interpret")
    interpret = mode == "interpret"
    if interpret and os.environ.get("TRITON_INTERPRET") != "1":
        raise RuntimeError(f"{TRITON_ENV}=interpret needs TRITON_INTERPRET=1 (Triton's CPU "
                           "interpreter)")
    device_ok = p.is_cuda or (interpret and p.device.type == "cpu")
    floats = (torch.float32, torch.float16, torch.bfloat16)
    dtype_ok = (all(x.dtype == torch.float32 for x in tensors)
                or (p.is_cuda and torch.is_autocast_enabled("cuda")
                    and all(x.dtype in floats for x in tensors)))
    if not (device_ok and dtype_ok):
        if forced:
            raise RuntimeError(f"{TRITON_ENV}={mode}: the Triton belief recursion needs float32 "
                               f"CUDA tensors, got {p.dtype} on {p.device}")
        return False
    module = _triton_module()
    if module is None:
        if forced:
            raise RuntimeError(f"{TRITON_ENV}={mode}: triton does not import here")
        return False
    if not forced:  # chosen by itself: only once the kernels have matched the torch loop here
        err = triton_self_test(p, tensors[3:], min_std)
        if err is not None:
            if err not in _WARNED:
                _WARNED.add(err)
                warnings.warn(f"the Triton belief recursion is not used: {err}; the torch loop "
                              f"runs instead (set {TRITON_ENV}=0 to silence)", stacklevel=3)
            return False
    return True


def belief_recursion(
    p: torch.Tensor, g: torch.Tensor, eps: torch.Tensor, w: RecursionWeights, min_std: float,
    *, reference: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(hs (K+1, B, D), qm, qs, z (K, B, S)) for time-major P (K, B, H1), G (K, B, 3D) and noise
    eps (K, B, S) (zeros: the mean latents). `reference=True` runs the plain autograd loop;
    otherwise the Triton loops where `use_triton` says so, else `BeliefRecursion`."""
    if reference or not torch.is_grad_enabled():
        # no gradient wanted (validation, evaluation): the loop alone is the same forward
        return reference_recursion(p, g, eps, w, min_std)
    args = (p.contiguous(), g.contiguous(), eps.contiguous())
    if use_triton(p, (*args, *w.tensors()), min_std):
        return TritonBeliefRecursion.apply(*args, min_std, *w.tensors())
    return BeliefRecursion.apply(*args, min_std, *w.tensors())
