"""Action encodings: vectorised phi (Eq. 6) against a slow per-item, per-segment reference."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from loader_fixtures import make_records, write_dataset

from dlo_data.stats import Normalizer
from dlo_data.torch_data import (
    TransitionDataset,
    WindowDataset,
    command_vector,
    grasp_targets,
    phi,
    phi_from_state,
)

N = 70


def phi_reference(state: np.ndarray, active: np.ndarray, index: np.ndarray, delta: np.ndarray,
                  tau: float = 5.0) -> np.ndarray:
    """Eq. 6 written out literally, one segment and one hand at a time."""
    out = np.zeros((N, 12))
    for i in range(N):
        for h in range(2):
            if not active[h]:
                continue  # the whole block stays zero for an idle hand
            ia = int(index[h])
            target = [state[ia, 0] + delta[h, 0], state[ia, 1] + delta[h, 1], state[ia, 2]]
            out[i, 6 * h : 6 * h + 6] = [*target, (i - ia) / N, math.exp(-abs(i - ia) / tau), 1.0]
    return out


def random_batch(b: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = np.random.default_rng(seed)
    state = g.normal(0, 0.2, (b, N, 3)).astype(np.float32)
    active = g.random((b, 2)) < 0.6
    index = g.integers(0, N, (b, 2))
    delta = g.uniform(-0.03, 0.03, (b, 2, 2)).astype(np.float32)
    return (torch.from_numpy(state), torch.from_numpy(active), torch.from_numpy(index),
            torch.from_numpy(delta))


def test_phi_matches_reference_on_random_data() -> None:
    state, active, index, delta = random_batch(64, seed=0)
    got = phi_from_state(state, index, delta, active)
    assert got.shape == (64, N, 12) and got.dtype == torch.float32
    for j in range(64):
        ref = phi_reference(state[j].numpy(), active[j].numpy(), index[j].numpy(),
                            delta[j].numpy())
        np.testing.assert_allclose(got[j].numpy(), ref, rtol=1e-6, atol=1e-7)


def test_phi_idle_hand_block_is_zero_and_leading_dims_work() -> None:
    state, active, index, delta = random_batch(12, seed=1)
    active[:, 1] = False
    index[:, 1] = 33
    got = phi_from_state(state.view(3, 4, N, 3), index.view(3, 4, 2), delta.view(3, 4, 2, 2),
                         active.view(3, 4, 2))
    assert got.shape == (3, 4, N, 12)
    assert (got[..., 6:] == 0).all()
    flat = phi_from_state(state, index, delta, active)
    torch.testing.assert_close(got.view(12, N, 12), flat)
    # the proximity weight peaks (1) at the grasped segment and decays with tau = 5
    j = int(torch.nonzero(active[:, 0])[0])
    i_a = int(index[j, 0])
    prox = flat[j, :, 4]
    assert float(prox[i_a]) == pytest.approx(1.0)
    if i_a + 5 < N:
        assert float(prox[i_a + 5]) == pytest.approx(math.exp(-1.0), rel=1e-6)


def test_targets_and_command_vector() -> None:
    state, active, index, delta = random_batch(16, seed=2)
    tgt = grasp_targets(state, index, delta, active)
    for j in range(16):
        for h in range(2):
            if active[j, h]:
                s = state[j, index[j, h]]
                torch.testing.assert_close(tgt[j, h, :2], s[:2] + delta[j, h])
                assert tgt[j, h, 2] == s[2]
            else:
                assert (tgt[j, h] == 0).all()
    table = grasp_targets(state, index, delta, active, z=0.0)
    assert (table[..., 2] == 0).all()
    cmd = command_vector(active, index, delta)
    assert cmd.shape == (16, 2, 4)
    torch.testing.assert_close(cmd[..., 0], active.float())
    torch.testing.assert_close(cmd[..., 1], index.float())
    torch.testing.assert_close(cmd[..., 2:], delta)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("f") / "ds", make_records(6, 7, seed=5))


def test_dataset_phi_equals_reference(root: Path, tmp_path: Path) -> None:
    ds = TransitionDataset(root, cache_dir=tmp_path, features=("phi", "target"))
    b = ds[np.arange(len(ds))]
    for j in range(len(ds)):
        ref = phi_reference(b["state"][j].numpy(), b["active"][j].numpy(),
                            b["index"][j].numpy(), b["delta"][j].numpy())
        np.testing.assert_allclose(b["phi"][j].numpy(), ref, rtol=1e-6, atol=1e-7)
    # windows compute the same per-transition features
    w = WindowDataset(root, 3, cache_dir=tmp_path, features=("phi",))
    wb = w[np.arange(len(w))]
    for j in range(0, len(w), 5):
        for t in range(3):
            ref = phi_reference(wb["states"][j, t].numpy(), wb["active"][j, t].numpy(),
                                wb["index"][j, t].numpy(), wb["delta"][j, t].numpy())
            np.testing.assert_allclose(wb["phi"][j, t].numpy(), ref, rtol=1e-6, atol=1e-7)


def test_normalised_features_keep_idle_hands_zero(root: Path, tmp_path: Path) -> None:
    nz = Normalizer.from_dataset(root)
    raw = TransitionDataset(root, cache_dir=tmp_path, features=("phi", "target", "displacement"))
    ds = TransitionDataset(root, cache_dir=tmp_path, features=("phi", "target", "displacement"),
                           normalizer=nz)
    r, b = raw[np.arange(len(raw))], ds[np.arange(len(ds))]
    torch.testing.assert_close(b["state"], nz.apply("state", r["state"]))
    torch.testing.assert_close(b["displacement"], nz.apply("displacement", r["displacement"]))
    idle = ~b["active"]
    assert (b["target"][idle] == 0).all() and (b["delta"][idle] == 0).all()
    act = b["active"]
    torch.testing.assert_close(b["target"][act], nz.apply("state", r["target"])[act])
    rebuilt = phi(b["target"], b["index"], b["active"])
    torch.testing.assert_close(b["phi"], rebuilt)
    torch.testing.assert_close(b["action"], r["action"])  # the raw command stays raw


def test_phi_table_path_matches_the_formula_for_every_index_and_dtype() -> None:
    """The table path (embedding_bag) against the arithmetic one: all 71 x 71 hand codes."""
    from dlo_data.torch_data.features import phi_formula

    codes = torch.cartesian_prod(torch.arange(N + 1), torch.arange(N + 1))  # N = idle
    active = codes < N
    index = torch.where(active, codes, 7)
    g = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.float64):
        target = torch.rand(len(codes), 2, 3, generator=g, dtype=dtype)
        fast = phi(target, index, active, tau=3.0)
        slow = phi_formula(target, index, active, tau=3.0)
        assert fast.dtype == dtype and fast.shape == (len(codes), N, 12)
        torch.testing.assert_close(fast, slow, rtol=1e-6, atol=1e-7)
    # an active index outside 0..N-1 and a half-precision target take the formula path
    odd = phi(target[:2].float(), torch.tensor([[80, 3], [-2, 5]]), torch.ones(2, 2, dtype=bool))
    torch.testing.assert_close(odd, phi_formula(target[:2].float(), torch.tensor(
        [[80, 3], [-2, 5]]), torch.ones(2, 2, dtype=bool)))
    half = phi(target[:4].half(), index[:4], active[:4])
    assert half.dtype == torch.float16
    # gradients still reach the targets
    t = target[:8].float().requires_grad_()
    phi(t, index[:8], active[:8]).sum().backward()
    assert t.grad is not None and float(t.grad.abs().sum()) > 0


def test_phi_into_a_given_buffer_matches() -> None:
    state, active, index, delta = random_batch(33, seed=5)
    want = phi_from_state(state, index, delta, active)
    buf = torch.full((33, N, 12), float("nan"))
    got = phi_from_state(state, index, delta, active, out=buf)
    assert got.data_ptr() == buf.data_ptr()
    torch.testing.assert_close(got, want)
    odd = index.clone()
    odd[0, 0], active[0, 0] = 90, True  # out of range: formula path, still into the buffer
    got = phi_from_state(state, odd, delta, active, out=buf)
    assert got.data_ptr() == buf.data_ptr() and torch.isfinite(got).all()


def test_phi_paths_give_the_same_bits_for_every_hand_code() -> None:
    """Into a buffer (index_select + batched outer product) and fresh (per-hand embedding_bag):
    the same bits as the pair-table gather plus a plain broadcast add, for all 71 x 71 codes."""
    from dlo_data.torch_data.features import _phi_table

    codes = torch.cartesian_prod(torch.arange(N + 1), torch.arange(N + 1))
    active = codes < N
    index = torch.where(active, codes, 7)
    g = torch.Generator().manual_seed(1)
    for dtype in (torch.float32, torch.float64):
        target = torch.randn(len(codes), 2, 3, generator=g, dtype=dtype) * 4
        target[0, 0, 0] = -0.0  # signed zeros survive
        table = _phi_table(N, 5.0, dtype, torch.device("cpu"))
        row = torch.zeros(len(codes), 1, 12, dtype=dtype)
        row.view(-1, 2, 6)[..., :3] = target * active[..., None]
        code = torch.where(active, codes, N)
        plain = (table[code[:, 0] * (N + 1) + code[:, 1]].view(-1, N, 12) + row)
        fresh = phi(target, index, active)
        into = phi(target, index, active, out=torch.full((len(codes), N, 12), float("nan"),
                                                         dtype=dtype))
        for got in (fresh, into):
            assert torch.equal(got, plain)
            assert torch.equal(torch.signbit(got), torch.signbit(plain))


def test_phi_from_state_into_a_buffer_is_the_two_step_path_bit_for_bit() -> None:
    """The loader's call (`out=`, fused on CPU: targets gathered into the reused tile) gives
    the bits of `grasp_targets` + `phi(out=)`: contiguous and strided states (the loader's
    s_t is a view into (s_t, s_t+1) pairs), both dtypes, every hand code, z given, leading
    dims, NaN and signed-zero states, a second call reusing the buffers; an index out of
    range and other dtypes take the two-step path. (NaN: as the two-step path into a
    buffer has it, in the target slots only; the fresh `embedding_bag` path spreads a NaN
    target over the item's row, 0 * NaN.)"""
    from dlo_data.torch_data import features as F

    codes = torch.cartesian_prod(torch.arange(N + 1), torch.arange(N + 1))
    active = codes < N
    index = torch.where(active, codes, 7)
    m = len(codes)
    g = torch.Generator().manual_seed(3)
    for dtype in (torch.float32, torch.float64):
        pairs = torch.randn(m, 2, N, 3, generator=g, dtype=dtype)
        pairs[0, 0, 0, 0] = -0.0
        pairs[5, 0, int(index[5, 0])] = float("nan")
        delta = torch.randn(m, 2, 2, generator=g, dtype=dtype) * 0.03
        for state in (pairs[:, 0].contiguous(), pairs[:, 0]):
            for z in (None, 0.0):
                want = phi(grasp_targets(state, index, delta, active, z=z), index, active,
                           out=torch.empty(m, N, 12, dtype=dtype))
                for _ in range(2):
                    buf = torch.full((m, N, 12), 7.0, dtype=dtype)
                    assert F._fused_ok(state, index, delta, active, buf)
                    got = phi_from_state(state, index, delta, active, z=z, out=buf)
                    assert got.data_ptr() == buf.data_ptr()
                    assert torch.equal(got.isnan(), want.isnan())
                    assert torch.equal(got.nan_to_num(), want.nan_to_num())
                    assert torch.equal(torch.signbit(got), torch.signbit(want))
    state, act, idx, delta = random_batch(24, seed=9)
    lead = (2, 3, 4)
    buf = torch.empty(*lead, N, 12)
    got = phi_from_state(state.view(*lead, N, 3), idx.view(*lead, 2), delta.view(*lead, 2, 2),
                         act.view(*lead, 2), out=buf)
    assert torch.equal(got.view(24, N, 12), phi_from_state(state, idx, delta, act))
    odd = idx.clone()
    odd[0, 0], act[0, 0] = 90, True  # out of range: not written by the fused path
    assert not F._phi_from_state_into(state, odd, delta, act, 5.0, None, buf.view(24, N, 12))
    assert not F._fused_ok(state.half(), idx, delta.half(), act, buf.view(24, N, 12).half())
