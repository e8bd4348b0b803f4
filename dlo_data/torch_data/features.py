"""Action encodings the field uses, computed per batch in torch (any leading dims, any device).

- `command_vector`: the paper's raw command, per hand (active, index, dx, dy) -> (..., 2, 4).
- `grasp_targets`: the commanded target position of each hand's grasped segment,
  (x_i + dx, y_i + dy, z) -> (..., 2, 3). z is the grasped segment's own z in s_t by default:
  the segment is picked from the table and placed back on it, so its resting height (about the
  rope radius above z = 0) is where the target lies; pass `z=0.0` for the table plane instead.
  An idle hand's target is (0, 0, 0), never a far-away sentinel.
- `phi`: the per-segment block of Eq. 6, for each hand A: target (3), signed index distance
  (i - i^A)/N, proximity exp(-|i - i^A|/tau), activity a^A; the whole block is zero when the
  hand is idle. Layout (..., N, 12) = [left 6 | right 6], each [tx, ty, tz, dist, prox, a].
"""

from __future__ import annotations

import functools
import threading

import torch

TAU = 5.0
PHI_PER_HAND = ("target_x", "target_y", "target_z", "index_distance", "proximity", "active")
PHI_DIM = 2 * len(PHI_PER_HAND)


def command_vector(active: torch.Tensor, index: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """(..., 2) bool, (..., 2) int, (..., 2, 2) float -> (..., 2, 4) float32."""
    return torch.cat([active[..., None].to(delta.dtype), index[..., None].to(delta.dtype), delta],
                     dim=-1)


def grasp_targets(
    state: torch.Tensor,
    index: torch.Tensor,
    delta: torch.Tensor,
    active: torch.Tensor,
    *,
    z: float | None = None,
) -> torch.Tensor:
    """state (..., N, 3), index (..., 2), delta (..., 2, 2), active (..., 2) -> (..., 2, 3)."""
    idx = index.long().clamp(0, state.shape[-2] - 1)
    grasped = torch.gather(state, -2, idx[..., None].expand(*idx.shape, 3))  # (..., 2, 3)
    xy = grasped[..., :2] + delta
    zz = grasped[..., 2:] if z is None else torch.full_like(grasped[..., 2:], float(z))
    target = torch.cat([xy, zz], dim=-1)
    return target * active[..., None].to(target.dtype)


def phi(
    target: torch.Tensor,
    index: torch.Tensor,
    active: torch.Tensor,
    *,
    n_segments: int = 70,
    tau: float = TAU,
    out: torch.Tensor | None = None,
    check_range: bool = True,
) -> torch.Tensor:
    """target (..., 2, 3), index (..., 2), active (..., 2) -> (..., N, 12), vectorised.

    The index-only part of the block (distance, proximity, activity of both hands) takes one of
    (N + 1)^2 values (each hand: grasped index 0..N-1, or idle), so it is a precomputed table
    row; the targets are added on top. One `embedding_bag` over a per-hand table sums, per
    item, the left hand's row, the right hand's and 6 target-weighted one-hot rows straight
    into the output: one pass over the output memory instead of a dozen broadcast passes
    (docs/full-scale.md). Dtypes the kernel lacks, and grasped indices outside 0..N-1, take
    the arithmetic path `phi_formula`.

    `check_range=False`: the caller guarantees every active index is in 0..N-1 (no host sync).

    `out` (contiguous, (..., N, 12), no grad): write there instead, by one gather of the pair
    table's rows plus a tiled add of the targets (`_add_targets`). About as fast as
    `embedding_bag` into fresh memory in isolation, and a reused buffer skips the page faults
    a fresh 14 MB output costs at batch 4096 inside a loader (docs/full-scale.md). Both paths
    give the same bits: every output element is one non-zero term plus zeros.
    """
    lead = index.shape[:-1]
    dtype = target.dtype
    if dtype not in (torch.float32, torch.float64) and target.device.type == "cpu":
        slow = phi_formula(target, index, active, n_segments=n_segments, tau=tau)
        return slow if out is None else out.copy_(slow)
    idx = index.reshape(-1, 2).long()
    act = active.reshape(-1, 2)
    # an active index outside 0..N-1: one min/max (a masked select cost 5x). The check reads
    # the answer on the host; `check_range=False` (indices known to lie in 0..N-1, e.g.
    # clamped) skips it, so a CUDA-graph-captured training step never waits on the host
    if check_range and idx.numel():
        lo, hi = torch.aminmax(torch.where(act, idx, 0))
        if bool((lo < 0) | (hi >= n_segments)):
            slow = phi_formula(target, index, active, n_segments=n_segments, tau=tau)
            return slow if out is None else out.copy_(slow)
    table = _phi_table(n_segments, float(tau), dtype, target.device)
    m = idx.shape[0]
    code = torch.where(act, idx, n_segments)  # n_segments = idle hand
    if out is not None:
        flat = out.view(m, n_segments * PHI_DIM)
        torch.index_select(table, 0, code[:, 0] * (n_segments + 1) + code[:, 1], out=flat)
        _add_targets(flat, target.reshape(m, 2, 3), act, n_segments)
        return out
    # fresh output: one embedding_bag over the per-hand table (left row + right row + 6
    # weighted target rows per item; 0.5 MB, cache-resident, vs the 17 MB pair table: ~1.5x
    # faster on CPU for the same sums, each output element has one non-zero term)
    hands = _phi_hand_table(n_segments, float(tau), dtype, target.device)
    rows = torch.empty(m, 8, dtype=torch.long, device=idx.device)
    rows[:, :2] = code
    rows[:, 1] += n_segments + 1
    rows[:, 2:] = torch.arange(2 * (n_segments + 1), 2 * (n_segments + 1) + 6,
                               device=idx.device)
    weights = torch.cat([torch.ones(m, 2, dtype=dtype, device=target.device),
                         (target.reshape(m, 2, 3) * act[..., None].to(dtype)).view(m, 6)], 1)
    out = torch.nn.functional.embedding_bag(rows, hands, mode="sum", per_sample_weights=weights)
    return out.view(*lead, n_segments, PHI_DIM)


def _add_targets(flat: torch.Tensor, target: torch.Tensor, act: torch.Tensor, n: int) -> None:
    """flat (m, n * 12) += each item's 12 target slots ([t_left, 0, t_right, 0]) on every
    segment, in place.

    On CPU a (m, 1, 12) row broadcast over n segments runs a 12-wide inner loop per segment
    and took half of phi's time at batch 4096 (3.3 of 6.3 ms, one thread). Here the row is
    first tiled k segments wide (k divides n, k <= 10: 10 for 70 segments) into a reused
    buffer, so the add runs 12 k-wide loops: about 2.5x faster, the same sums element for
    element (docs/full-scale.md). Other devices keep the plain broadcast add.
    """
    m, dtype = flat.shape[0], flat.dtype
    k = _tile_width(n) if flat.device.type == "cpu" else 1
    tile = (_scratch(m, k * PHI_DIM, dtype) if k > 1 else
            torch.empty(m, PHI_DIM, dtype=dtype, device=flat.device))
    first = tile[:, :PHI_DIM].view(m, 2, 6)
    first[..., 3:].zero_()
    torch.mul(target, act[..., None].to(dtype), out=first[..., :3])
    width = PHI_DIM
    while width < k * PHI_DIM:  # doubling copies: log2(k) wide ones, not k narrow ones
        step = min(width, k * PHI_DIM - width)
        tile[:, width : width + step].copy_(tile[:, :step])
        width += step
    flat.view(m, n // k, k * PHI_DIM).add_(tile[:, None])


@functools.lru_cache(maxsize=64)
def _tile_width(n: int) -> int:
    """The largest divisor of n up to 10: segments per tile in `_add_targets`."""
    return max([k for k in range(1, min(n, 10) + 1) if n % k == 0], default=1)


_SCRATCH = threading.local()


def _scratch(m: int, width: int, dtype: torch.dtype) -> torch.Tensor:
    """A (m, width) CPU buffer reused by this thread: a fresh 2 MB temporary per batch page-
    faults on every call (it cost as much as the add); one per thread, so threads never share
    one."""
    buf = getattr(_SCRATCH, "buf", None)
    if buf is None or buf.shape != (m, width) or buf.dtype != dtype:
        buf = _SCRATCH.buf = torch.empty(m, width, dtype=dtype)
    return buf


@functools.lru_cache(maxsize=8)
def _phi_table(n: int, tau: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """((N+1)^2 + 6, N * 12): row l * (N+1) + r = the index-only block for left code l and
    right code r (code N = idle, all zero); the last 6 rows are one-hot target slots."""
    seg = torch.arange(n, dtype=torch.float64)
    d = seg[None, :] - seg[:, None]  # [grasped index, segment] = i - i^A
    hand = torch.zeros(n + 1, n, 3, dtype=torch.float64)
    hand[:n, :, 0] = d / n
    hand[:n, :, 1] = torch.exp(-d.abs() / tau)
    hand[:n, :, 2] = 1.0
    pair = torch.zeros(n + 1, n + 1, n, 2, 6, dtype=torch.float64)
    pair[:, :, :, 0, 3:] = hand[:, None]
    pair[:, :, :, 1, 3:] = hand[None, :]
    onehot = torch.zeros(2, 3, n, 2, 6, dtype=torch.float64)
    for h in range(2):
        for j in range(3):
            onehot[h, j, :, h, j] = 1.0
    table = torch.cat([pair.reshape(-1, n * PHI_DIM), onehot.reshape(6, n * PHI_DIM)])
    return table.to(dtype=dtype, device=device)


@functools.lru_cache(maxsize=8)
def _phi_hand_table(n: int, tau: float, dtype: torch.dtype,
                    device: torch.device) -> torch.Tensor:
    """(2 (N+1) + 6, N * 12): row c = the left hand's block for code c (right idle), row
    N + 1 + c the right hand's (left idle), then the 6 one-hot target rows: what
    `embedding_bag` sums per item (left + right + weighted targets)."""
    pair = _phi_table(n, tau, dtype, device)
    codes = torch.arange(n + 1, device=device)
    return torch.cat([pair[codes * (n + 1) + n], pair[n * (n + 1) + codes], pair[-6:]])


def phi_formula(
    target: torch.Tensor,
    index: torch.Tensor,
    active: torch.Tensor,
    *,
    n_segments: int = 70,
    tau: float = TAU,
) -> torch.Tensor:
    """Eq. 6 computed arithmetically (any index, any dtype); `phi` is the fast path."""
    dtype = target.dtype
    lead = index.shape[:-1]
    seg = torch.arange(n_segments, device=target.device, dtype=dtype)
    a = active.to(dtype)  # (..., 2)
    a_n = a[..., None, :]  # (..., 1, 2)
    d = seg[:, None] - index.to(dtype)[..., None, :]  # (..., N, 2): i - i^A
    out = torch.empty(*lead, n_segments, 2, 6, dtype=dtype, device=target.device)
    out[..., :3] = (target * a[..., None])[..., None, :, :]
    torch.mul(d, a_n / n_segments, out=out[..., 3])
    torch.mul(torch.exp(d.abs_().mul_(-1.0 / tau)), a_n, out=out[..., 4])
    out[..., 5] = a_n
    return out.view(*lead, n_segments, PHI_DIM)


def phi_from_state(
    state: torch.Tensor,
    index: torch.Tensor,
    delta: torch.Tensor,
    active: torch.Tensor,
    *,
    tau: float = TAU,
    z: float | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """phi straight from (s_t, u_t): targets from the grasped segments, then Eq. 6.

    With `out` on CPU (the loader's call), `_phi_from_state_into`: the same bits in fewer
    passes."""
    if out is not None and _fused_ok(state, index, delta, active, out):
        if _phi_from_state_into(state, index, delta, active, tau, z, out):
            return out
    target = grasp_targets(state, index, delta, active, z=z)
    return phi(target, index, active, n_segments=state.shape[-2], tau=tau, out=out)


def _fused_ok(state: torch.Tensor, index: torch.Tensor, delta: torch.Tensor,
              active: torch.Tensor, out: torch.Tensor) -> bool:
    """The inputs `_phi_from_state_into` takes: CPU, one float dtype throughout (no
    promotion to keep), bool activity, a contiguous output of the right shape, no grad."""
    return (state.device.type == "cpu" and state.dtype in (torch.float32, torch.float64)
            and delta.dtype == state.dtype and out.dtype == state.dtype
            and active.dtype == torch.bool and out.is_contiguous() and index.numel() > 0
            and state.shape[:-2] == index.shape[:-1] == active.shape[:-1]
            and delta.shape == (*index.shape, 2) and state.shape[-1] == 3
            and out.shape == (*index.shape[:-1], state.shape[-2], PHI_DIM)
            and not (state.requires_grad or delta.requires_grad or out.requires_grad))


def _phi_from_state_into(state: torch.Tensor, index: torch.Tensor, delta: torch.Tensor,
                         active: torch.Tensor, tau: float, z: float | None,
                         out: torch.Tensor) -> bool:
    """`grasp_targets` + `phi(..., out=out)` with the targets gathered straight into the
    first segment of the reused tile `_add_targets` adds (its zero slots made once, when the
    buffer is, instead of every batch), the activity applied once (t * a * a is t * a, bit
    for bit, for a in {0, 1}) and, for contiguous states, the grasped segments read by one
    gather over the flat (m, N * 3) rows. About 10-15 % faster at batch 4096 on one thread
    (docs/full-scale.md); tests/test_torch_features.py holds it to the two-step path.
    False (nothing written) for an active index outside 0..N-1: the caller's path handles
    it."""
    n = state.shape[-2]
    m = index.numel() // 2
    idx = index.reshape(m, 2).long()
    act = active.reshape(m, 2)
    lo, hi = torch.aminmax(torch.where(act, idx, 0))
    if bool((lo < 0) | (hi >= n)):
        return False
    dtype = state.dtype
    k = _tile_width(n)
    tile = _zero_tile(m, k * PHI_DIM, dtype)
    clamped = idx.clamp(0, n - 1)
    st = state.reshape(m, n, 3)
    if st.is_contiguous():
        cols = (clamped * 3).unsqueeze(-1) + torch.arange(3)
        grasped = torch.gather(st.view(m, n * 3), 1, cols.view(m, 6)).view(m, 2, 3)
    else:
        grasped = torch.gather(st, -2, clamped[..., None].expand(m, 2, 3))
    if z is not None:
        grasped[..., 2] = float(z)
    grasped[..., :2] += delta.reshape(m, 2, 2)
    torch.mul(grasped, act[..., None].to(dtype), out=tile[:, :PHI_DIM].view(m, 2, 6)[..., :3])
    width = PHI_DIM
    while width < k * PHI_DIM:  # doubling copies, as in `_add_targets`
        step = min(width, k * PHI_DIM - width)
        tile[:, width : width + step].copy_(tile[:, :step])
        width += step
    table = _phi_table(n, float(tau), dtype, state.device)
    code = torch.where(act, idx, n)
    flat = out.view(m, n * PHI_DIM)
    torch.index_select(table, 0, code[:, 0] * (n + 1) + code[:, 1], out=flat)
    flat.view(m, n // k, k * PHI_DIM).add_(tile[:, None])
    return True


def _zero_tile(m: int, width: int, dtype: torch.dtype) -> torch.Tensor:
    """This thread's (m, width) target tile for `_phi_from_state_into`, zero where no target
    is ever written (the index slots), so those need no clearing per batch."""
    buf = getattr(_SCRATCH, "zero_tile", None)
    if buf is None or buf.shape != (m, width) or buf.dtype != dtype:
        buf = _SCRATCH.zero_tile = torch.zeros(m, width, dtype=dtype)
    return buf
