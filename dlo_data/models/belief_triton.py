"""The belief recursion as two persistent Triton kernels: one for the whole forward loop over t,
one for the whole backward loop.

Why: in the CUDA-graph training step the torch loop of `dlo_data.models.belief.BeliefRecursion`
is ~26 tiny kernels per step (56 steps forward and back, ~1,450 of a step's ~1,980 kernels on an
H100), and their fixed cost, not arithmetic, sets the pace. Here each program owns BLOCK_B rows
of the batch and runs every step t itself: the weights are read from L2 each step, and what one
layer writes the next reads back after a CTA barrier (`tl.debug_barrier`), so the activations the
backward needs are saved on the way for free. The weight gradients stay outside, as one matmul
over all K x B rows each; the autograd function around these kernels, `TritonBeliefRecursion`,
and the choice between them and the torch loop live in `dlo_data.models.belief`, which imports
this module only where the Triton path is taken (it needs triton).

The math is the torch path's, step for step (see `dlo_data.models.belief`): ELU (alpha 1),
softplus with threshold 20, torch's GRUCell gate order (r, u, n), z = qm + qs * eps, qs =
softplus(raw) + min_std. expm1, log1p and tanh are written with exp/log in their accurate
(Kahan) forms, since `libdevice` does not run under Triton's CPU interpreter, which the tests use.
Matmuls are `tl.dot` on 32-column chunks with the reduction dimension padded to a power of two by
masked loads (D 96 -> 128, H1 160 -> 256); precision "ieee" (exact fp32) or "tf32".

Only float32, contiguous, time-major tensors; no host synchronisation and no value-dependent
allocation, so the kernels are captured in the trainer's CUDA graph like any other.
"""

from __future__ import annotations

import os

import torch
import triton
import triton.language as tl

CHUNK = 32  # output columns a program computes per tl.dot


def _pow2(n: int) -> int:
    return max(16, triton.next_power_of_2(n))


def launch_config() -> tuple[int, int]:
    """(BLOCK_B, num_warps): env DLO_DATA_TRITON_BLOCK_B / DLO_DATA_TRITON_WARPS, 16 and 8 by
    default (two programs at batch 32: each reads the weights once a step). Why 8 warps: compiled
    offline for sm_90 (triton 3.5, no GPU run), ptxas spilled ~1-2 KB a thread at 8 warps and up
    to ~12 KB in the backward at 4."""
    block_b = int(os.environ.get("DLO_DATA_TRITON_BLOCK_B", "16"))
    warps = int(os.environ.get("DLO_DATA_TRITON_WARPS", "8"))
    if block_b < 16 or block_b & (block_b - 1):
        raise ValueError(f"DLO_DATA_TRITON_BLOCK_B must be a power of two >= 16, not {block_b}")
    return block_b, warps


# -- small device helpers ------------------------------------------------------------------------
@triton.jit
def _ld(base, rows, rmask, ld, c0, c_end, CP: tl.constexpr):
    """(BB, CP) tile: base[rows, c0 + j] for c0 + j < c_end, zero elsewhere (row stride ld)."""
    c = c0 + tl.arange(0, CP)
    return tl.load(base + rows[:, None] * ld + c[None, :],
                   mask=rmask[:, None] & (c[None, :] < c_end), other=0.0)


@triton.jit
def _st(base, rows, rmask, ld, c0, c_end, CP: tl.constexpr, val):
    c = c0 + tl.arange(0, CP)
    tl.store(base + rows[:, None] * ld + c[None, :], val,
             mask=rmask[:, None] & (c[None, :] < c_end))


@triton.jit
def _w(zt, w, sk, sj, k0, k_end, KP: tl.constexpr, c0, c_end, BN: tl.constexpr):
    """(KP, BN) weight tile: w[(k0 + k) * sk + (c0 + j) * sj], masked to k0 + k < k_end and
    c0 + j < c_end. sk = 1, sj = row length gives W^T (forward); sk = row length, sj = 1, W.
    zt is 0 at run time but unknown to the compiler (step * the ZS argument): without it the
    addresses of every weight element, the same each step, are hoisted out of the loop over t
    and kept live in registers (hundreds of 64-bit values: ptxas spills them)."""
    k = k0 + (tl.arange(0, KP) + zt) % KP
    j = c0 + tl.arange(0, BN)
    return tl.load(w + k[:, None] * sk + j[None, :] * sj,
                   mask=(k[:, None] < k_end) & (j[None, :] < c_end), other=0.0)


@triton.jit
def _vec(b, c0, c_end, BN: tl.constexpr):
    c = c0 + tl.arange(0, BN)
    return tl.load(b + c, mask=c < c_end, other=0.0)[None, :]


@triton.jit
def _expm1(x):
    """exp(x) - 1 to a few ulp (Kahan: x if u == 1, -1 if u - 1 == -1, else (u - 1) x / log u)."""
    u = tl.exp(x)
    um1 = u - 1.0
    lu = tl.log(tl.where((u == 1.0) | (u == 0.0), 2.0, u))
    return tl.where(u == 1.0, x, tl.where(um1 == -1.0, -1.0, um1 * x / lu))


@triton.jit
def _log1p(y):
    """log(1 + y) to a few ulp (Kahan: log(u) * y / (u - 1), u = 1 + y), y >= 0 here."""
    u = 1.0 + y
    den = tl.where(u == 1.0, 1.0, u - 1.0)
    return tl.where(u == 1.0, y, tl.log(u) * y / den)


@triton.jit
def _elu(x):
    return tl.where(x > 0.0, x, _expm1(tl.minimum(x, 0.0)))


@triton.jit
def _softplus(x):  # torch: x if x > 20 else log1p(exp(x))
    return tl.where(x > 20.0, x, _log1p(tl.exp(tl.minimum(x, 20.0))))


@triton.jit
def _tanh(x):
    """tanh from expm1 of -2|x| (accurate near 0, exact +-1 far out)."""
    m = _expm1(-2.0 * tl.abs(x))
    t = -m / (2.0 + m)
    return tl.where(x < 0.0, -t, t)


@triton.jit
def _sigmoid(x):
    return 1.0 / (1.0 + tl.exp(-x))


# -- the forward loop ----------------------------------------------------------------------------
@triton.jit(do_not_specialize=["ZS"])
def _belief_fwd(p, g, eps, w1h, w2, b2, w3, b3, wz, whh, bhh,
                hs, e1, e2, raw, qm, qs, z, gr, gu, gn, ghn,
                B, K, min_std, LW1, LWZ, ZS,
                D: tl.constexpr, H1: tl.constexpr, S: tl.constexpr,
                DP: tl.constexpr, HP: tl.constexpr, SP: tl.constexpr,
                BB: tl.constexpr, BN: tl.constexpr, PREC: tl.constexpr):
    rows = tl.program_id(0) * BB + tl.arange(0, BB)
    rmask = rows < B
    G3: tl.constexpr = 3 * D
    for n0 in tl.static_range(0, D, BN):  # h_0 = 0
        _st(hs, rows, rmask, D, n0, D, BN, tl.zeros((BB, BN), dtype=tl.float32))
    tl.debug_barrier()
    for t in range(0, K):
        zt = t * ZS
        h_t = hs + t * B * D
        h = _ld(h_t, rows, rmask, D, 0, D, DP)
        # e1 = elu(P[t] + h W1h^T)
        e1_t = e1 + t * B * H1
        p_t = p + t * B * H1
        for n0 in tl.static_range(0, H1, BN):
            a = tl.dot(h, _w(zt, w1h, 1, LW1, 0, D, DP, n0, H1, BN), input_precision=PREC)
            a = a + _ld(p_t, rows, rmask, H1, n0, H1, BN)
            _st(e1_t, rows, rmask, H1, n0, H1, BN, _elu(a))
        tl.debug_barrier()
        # e2 = elu(e1 W2^T + b2)
        x = _ld(e1_t, rows, rmask, H1, 0, H1, HP)
        e2_t = e2 + t * B * H1
        for n0 in tl.static_range(0, H1, BN):
            a = tl.dot(x, _w(zt, w2, 1, H1, 0, H1, HP, n0, H1, BN), input_precision=PREC)
            a = a + _vec(b2, n0, H1, BN)
            _st(e2_t, rows, rmask, H1, n0, H1, BN, _elu(a))
        tl.debug_barrier()
        # o = e2 W3^T + b3 = (qm, raw); qs = softplus(raw) + min_std; z = qm + qs eps
        x = _ld(e2_t, rows, rmask, H1, 0, H1, HP)
        m = tl.dot(x, _w(zt, w3, 1, H1, 0, H1, HP, 0, S, SP), input_precision=PREC)
        m = m + _vec(b3, 0, S, SP)
        rw = tl.dot(x, _w(zt, w3, 1, H1, 0, H1, HP, S, 2 * S, SP), input_precision=PREC)
        rw = rw + _vec(b3, S, 2 * S, SP)
        sd = _softplus(rw) + min_std
        s_off = t * B * S
        zz = m + sd * _ld(eps + s_off, rows, rmask, S, 0, S, SP)
        _st(qm + s_off, rows, rmask, S, 0, S, SP, m)
        _st(qs + s_off, rows, rmask, S, 0, S, SP, sd)
        _st(z + s_off, rows, rmask, S, 0, S, SP, zz)
        _st(raw + s_off, rows, rmask, S, 0, S, SP, rw)
        # gi = G[t] + z Wz^T, gh = h Whh^T + bhh, GRU gates (r, u, n), h' = n + u (h - n)
        g_t = g + t * B * G3
        d_off = t * B * D
        for n0 in tl.static_range(0, D, BN):
            i_r = tl.dot(zz, _w(zt, wz, 1, LWZ, 0, S, SP, n0, D, BN), input_precision=PREC)
            i_u = tl.dot(zz, _w(zt, wz, 1, LWZ, 0, S, SP, D + n0, 2 * D, BN), input_precision=PREC)
            i_n = tl.dot(zz, _w(zt, wz, 1, LWZ, 0, S, SP, 2 * D + n0, G3, BN), input_precision=PREC)
            h_r = tl.dot(h, _w(zt, whh, 1, D, 0, D, DP, n0, D, BN), input_precision=PREC)
            h_u = tl.dot(h, _w(zt, whh, 1, D, 0, D, DP, D + n0, 2 * D, BN), input_precision=PREC)
            h_n = tl.dot(h, _w(zt, whh, 1, D, 0, D, DP, 2 * D + n0, G3, BN), input_precision=PREC)
            i_r = i_r + _ld(g_t, rows, rmask, G3, n0, D, BN)
            i_u = i_u + _ld(g_t, rows, rmask, G3, D + n0, 2 * D, BN)
            i_n = i_n + _ld(g_t, rows, rmask, G3, 2 * D + n0, G3, BN)
            h_r = h_r + _vec(bhh, n0, D, BN)
            h_u = h_u + _vec(bhh, D + n0, 2 * D, BN)
            h_n = h_n + _vec(bhh, 2 * D + n0, G3, BN)
            r = _sigmoid(i_r + h_r)
            u = _sigmoid(i_u + h_u)
            nn = _tanh(i_n + r * h_n)
            hc = _ld(h_t, rows, rmask, D, n0, D, BN)
            _st(h_t + B * D, rows, rmask, D, n0, D, BN, nn + u * (hc - nn))
            _st(gr + d_off, rows, rmask, D, n0, D, BN, r)
            _st(gu + d_off, rows, rmask, D, n0, D, BN, u)
            _st(gn + d_off, rows, rmask, D, n0, D, BN, nn)
            _st(ghn + d_off, rows, rmask, D, n0, D, BN, h_n)
        tl.debug_barrier()


# -- the backward loop ---------------------------------------------------------------------------
@triton.jit(do_not_specialize=["ZS"])
def _belief_bwd(d_hs, d_qm, d_qs, d_z, eps, hs, e1, e2, raw, gr, gu, gn, ghn,
                w1h, w2, w3, wz, whh,
                dh, da1, da2, do, dgi, dgh,
                B, K, LW1, LWZ, ZS,
                D: tl.constexpr, H1: tl.constexpr, S: tl.constexpr,
                DP: tl.constexpr, HP: tl.constexpr, SP: tl.constexpr,
                BB: tl.constexpr, BN: tl.constexpr, PREC: tl.constexpr):
    rows = tl.program_id(0) * BB + tl.arange(0, BB)
    rmask = rows < B
    G3: tl.constexpr = 3 * D
    S2: tl.constexpr = 2 * S
    for n0 in tl.static_range(0, D, BN):  # dL/dh_K = d_hs[K]
        v = _ld(d_hs + K * B * D, rows, rmask, D, n0, D, BN)
        _st(dh + K * B * D, rows, rmask, D, n0, D, BN, v)
    tl.debug_barrier()
    for i in range(0, K):
        t = K - 1 - i
        # hoisted weight addresses compile better here than in the forward (offline sm_90,
        # 8 warps: 2 KB of spills against 3.4 KB with zt = i * ZS), so ZS is not used
        zt = 0
        d_off = t * B * D
        dh_next = dh + d_off + B * D  # dL/dh_{t+1}, complete
        dgi_t = dgi + t * B * G3
        dgh_t = dgh + t * B * G3
        # the GRU gates' backward (torch's GRUCell)
        for n0 in tl.static_range(0, D, BN):
            dhc = _ld(dh_next, rows, rmask, D, n0, D, BN)
            r = _ld(gr + d_off, rows, rmask, D, n0, D, BN)
            u = _ld(gu + d_off, rows, rmask, D, n0, D, BN)
            nn = _ld(gn + d_off, rows, rmask, D, n0, D, BN)
            hn = _ld(ghn + d_off, rows, rmask, D, n0, D, BN)
            hc = _ld(hs + d_off, rows, rmask, D, n0, D, BN)
            dn = dhc * (1.0 - u)
            dan = dn * (1.0 - nn * nn)
            dar = dan * hn * r * (1.0 - r)
            dau = dhc * (hc - nn) * u * (1.0 - u)
            _st(dgi_t, rows, rmask, G3, n0, D, BN, dar)
            _st(dgi_t, rows, rmask, G3, D + n0, 2 * D, BN, dau)
            _st(dgi_t, rows, rmask, G3, 2 * D + n0, G3, BN, dan)
            _st(dgh_t, rows, rmask, G3, n0, D, BN, dar)
            _st(dgh_t, rows, rmask, G3, D + n0, 2 * D, BN, dau)
            _st(dgh_t, rows, rmask, G3, 2 * D + n0, G3, BN, dan * r)
        tl.debug_barrier()
        # dz = d_z[t] + dgi Wz; do = (dz + d_qm[t], softplus'(raw) (d_qs[t] + dz eps[t]))
        s_off = t * B * S
        dz = _ld(d_z + s_off, rows, rmask, S, 0, S, SP)
        for gate in tl.static_range(0, 3):
            a = _ld(dgi_t, rows, rmask, G3, gate * D, gate * D + D, DP)
            dz += tl.dot(a, _w(zt, wz, LWZ, 1, gate * D, gate * D + D, DP, 0, S, SP),
                         input_precision=PREC)
        d_m = dz + _ld(d_qm + s_off, rows, rmask, S, 0, S, SP)
        gs = _ld(d_qs + s_off, rows, rmask, S, 0, S, SP) + dz * _ld(eps + s_off, rows, rmask, S,
                                                                     0, S, SP)
        rw = _ld(raw + s_off, rows, rmask, S, 0, S, SP)
        ex = tl.exp(tl.minimum(rw, 20.0))
        d_r = tl.where(rw > 20.0, gs, gs * ex / (ex + 1.0))
        do_t = do + t * B * S2
        _st(do_t, rows, rmask, S2, 0, S, SP, d_m)
        _st(do_t, rows, rmask, S2, S, S2, SP, d_r)
        # da2 = elu'(e2) * (do W3)
        e2_t = e2 + t * B * H1
        da2_t = da2 + t * B * H1
        for n0 in tl.static_range(0, H1, BN):
            a = tl.dot(d_m, _w(zt, w3, H1, 1, 0, S, SP, n0, H1, BN), input_precision=PREC)
            a += tl.dot(d_r, _w(zt, w3, H1, 1, S, S2, SP, n0, H1, BN), input_precision=PREC)
            e = _ld(e2_t, rows, rmask, H1, n0, H1, BN)
            _st(da2_t, rows, rmask, H1, n0, H1, BN, tl.where(e <= 0.0, a * (e + 1.0), a))
        tl.debug_barrier()
        # da1 = elu'(e1) * (da2 W2)
        x = _ld(da2_t, rows, rmask, H1, 0, H1, HP)
        e1_t = e1 + t * B * H1
        da1_t = da1 + t * B * H1
        for n0 in tl.static_range(0, H1, BN):
            a = tl.dot(x, _w(zt, w2, H1, 1, 0, H1, HP, n0, H1, BN), input_precision=PREC)
            e = _ld(e1_t, rows, rmask, H1, n0, H1, BN)
            _st(da1_t, rows, rmask, H1, n0, H1, BN, tl.where(e <= 0.0, a * (e + 1.0), a))
        tl.debug_barrier()
        # dL/dh_t = dh_{t+1} u + dgh Whh + da1 W1h + d_hs[t]
        x = _ld(da1_t, rows, rmask, H1, 0, H1, HP)
        g_r = _ld(dgh_t, rows, rmask, G3, 0, D, DP)
        g_u = _ld(dgh_t, rows, rmask, G3, D, 2 * D, DP)
        g_n = _ld(dgh_t, rows, rmask, G3, 2 * D, G3, DP)
        for n0 in tl.static_range(0, D, BN):
            a = tl.dot(x, _w(zt, w1h, LW1, 1, 0, H1, HP, n0, D, BN), input_precision=PREC)
            a += tl.dot(g_r, _w(zt, whh, D, 1, 0, D, DP, n0, D, BN), input_precision=PREC)
            a += tl.dot(g_u, _w(zt, whh, D, 1, D, 2 * D, DP, n0, D, BN), input_precision=PREC)
            a += tl.dot(g_n, _w(zt, whh, D, 1, 2 * D, G3, DP, n0, D, BN), input_precision=PREC)
            a += _ld(dh_next, rows, rmask, D, n0, D, BN) * _ld(gu + d_off, rows, rmask, D, n0,
                                                               D, BN)
            a += _ld(d_hs + d_off, rows, rmask, D, n0, D, BN)
            _st(dh + d_off, rows, rmask, D, n0, D, BN, a)
        tl.debug_barrier()


# -- the autograd function -----------------------------------------------------------------------
def precision() -> str:
    """tl.dot's input precision: tf32 exactly when torch's matmuls may use TF32."""
    return "tf32" if torch.backends.cuda.matmul.allow_tf32 else "ieee"


def _dims(weights: tuple[torch.Tensor, ...]) -> dict[str, int]:
    w1h, w2, _, w3, _, wz, whh, _ = weights
    d, h1, s = whh.shape[1], w2.shape[0], wz.shape[1]
    if (w1h.shape != (h1, d) or w3.shape != (2 * s, h1) or wz.shape[0] != 3 * d
            or whh.shape[0] != 3 * d):
        raise ValueError("belief recursion weights of inconsistent shapes")
    return dict(D=d, H1=h1, S=s, DP=_pow2(d), HP=_pow2(h1), SP=_pow2(s))


def _check(*xs: torch.Tensor) -> None:
    for x in xs:
        if x.dtype != torch.float32 or not x.is_contiguous():
            raise ValueError("the Triton belief recursion takes contiguous float32 tensors, "
                             f"got {x.dtype} {'contiguous' if x.is_contiguous() else 'strided'}")


def kernel_weights(weights: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    """The weights as the kernels read them: rows may be strided (W1h and Wz are column slices
    of the model's matrices, read in place), elements within a row contiguous."""
    out = []
    for i, w in enumerate(weights):
        strided_ok = i in (0, 5) and w.dim() == 2 and w.stride(1) == 1
        out.append(w if w.is_contiguous() or strided_ok else w.contiguous())
    return tuple(out)


def forward_kernel(p: torch.Tensor, g: torch.Tensor, eps: torch.Tensor, min_std: float,
                   weights: tuple[torch.Tensor, ...], prec: str
                   ) -> tuple[torch.Tensor, ...]:
    """Run the forward loop: (hs, e1, e2, raw, qm, qs, z, r, u, n, h_n), all time-major."""
    dims = _dims(weights)
    _check(p, g, eps, *(w for i, w in enumerate(weights) if i not in (0, 5)))
    if any(w.dtype != torch.float32 or w.stride(-1) != 1 for w in weights):
        raise ValueError("the Triton belief recursion takes float32 weights with contiguous rows")
    k, b = p.shape[:2]
    d, h1, s = dims["D"], dims["H1"], dims["S"]
    hs = p.new_empty(k + 1, b, d)
    e1, e2 = p.new_empty(k, b, h1), p.new_empty(k, b, h1)
    raw, qm, qs, z = (p.new_empty(k, b, s) for _ in range(4))
    gates = tuple(p.new_empty(k, b, d) for _ in range(4))
    block_b, warps = launch_config()
    _belief_fwd[(triton.cdiv(b, block_b),)](
        p, g, eps, *weights, hs, e1, e2, raw, qm, qs, z, *gates, b, k, float(min_std),
        weights[0].stride(0), weights[5].stride(0), 0,
        BB=block_b, BN=CHUNK, PREC=prec, num_warps=warps, num_stages=1, **dims)
    return (hs, e1, e2, raw, qm, qs, z, *gates)


def backward_kernel(d_hs: torch.Tensor, d_qm: torch.Tensor, d_qs: torch.Tensor,
                    d_z: torch.Tensor, eps: torch.Tensor, saved: tuple[torch.Tensor, ...],
                    weights: tuple[torch.Tensor, ...], prec: str
                    ) -> tuple[torch.Tensor, ...]:
    """Run the backward loop: (da1, da2, do, dgi, dgh), time-major (K, B, ...)."""
    hs, e1, e2, raw, gr, gu, gn, ghn = saved
    w1h, w2, _, w3, _, wz, whh, _ = weights
    dims = _dims(weights)
    _check(d_hs, d_qm, d_qs, d_z, eps, *saved, w2, w3, whh)
    k, b = e1.shape[:2]
    d, h1, s = dims["D"], dims["H1"], dims["S"]
    dh = hs.new_empty(k + 1, b, d)
    da1, da2 = hs.new_empty(k, b, h1), hs.new_empty(k, b, h1)
    do = hs.new_empty(k, b, 2 * s)
    dgi, dgh = hs.new_empty(k, b, 3 * d), hs.new_empty(k, b, 3 * d)
    block_b, warps = launch_config()
    _belief_bwd[(triton.cdiv(b, block_b),)](
        d_hs, d_qm, d_qs, d_z, eps, hs, e1, e2, raw, gr, gu, gn, ghn,
        w1h, w2, w3, wz, whh, dh, da1, da2, do, dgi, dgh, b, k, w1h.stride(0), wz.stride(0), 0,
        BB=block_b, BN=CHUNK, PREC=prec, num_warps=warps, num_stages=1, **dims)
    return da1, da2, do, dgi, dgh
