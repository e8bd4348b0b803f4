"""The Triton belief recursion (`dlo_data.models.belief_triton`) against the torch loop.

Forward outputs and every gradient (dP, dG, all eight weights) of the two persistent kernels
must equal `BeliefRecursion` (and `reference_recursion`) in float32 to rounding, at the
trainer's shape (K = 56, B = 32) and at an odd one (B = 5, K = 3: masked rows, partial block),
with nonzero upstream gradients on all four outputs.

Where there is no GPU the kernels run under Triton's CPU interpreter; run as

    PYTHONPATH=$PWD:<a triton install> TRITON_INTERPRET=1 python -m pytest -q \
        tests/test_models_belief_triton.py

(exact fp32 dots there; ~1-2 min on 2 CPU cores). On CUDA the same tests run the compiled
kernels with input_precision "ieee".
"""

from __future__ import annotations

import os

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("triton", reason="triton is not installed: the Triton belief recursion "
                    "(dlo_data/models/belief_triton.py) is NOT tested here")

INTERPRET = os.environ.get("TRITON_INTERPRET") == "1"
if not INTERPRET and not torch.cuda.is_available():
    pytest.skip("no CUDA and TRITON_INTERPRET is not 1: the Triton belief recursion is NOT "
                "tested (run with TRITON_INTERPRET=1 to use Triton's CPU interpreter)",
                allow_module_level=True)
if INTERPRET:
    # triton 3.5's interpreter takes int() of a 1-element array (a loop bound), which numpy >=
    # 2.4 refuses; read the element instead. Interpreter only: the compiled kernels are untouched.
    from triton.runtime import interpreter as _interp

    _patch_tensor = _interp._patch_lang_tensor

    def _patched(tensor, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        _patch_tensor(tensor, *args, **kwargs)  # triton >= 3.6 passes a patch scope too
        tensor.__index__ = lambda self: int(self.handle.data.reshape(-1)[0])

    _interp._patch_lang_tensor = _patched

from dlo_data.models.belief import (  # noqa: E402
    TRITON_ENV,
    BeliefRecursion,
    RecursionWeights,
    TritonBeliefRecursion,
    belief_recursion,
    reference_recursion,
)
from dlo_data.models.forwarddlo import ForwardDLO, Normalization  # noqa: E402

DEVICE = torch.device("cpu" if INTERPRET else "cuda")
D, S, H1 = 96, 32, 160
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")


@pytest.fixture(autouse=True)
def _exact_fp32() -> None:
    matmul = torch.backends.cuda.matmul
    saved, matmul.allow_tf32 = matmul.allow_tf32, False  # tl.dot "ieee", cuBLAS exact too
    yield
    matmul.allow_tf32 = saved


def _inputs(k: int, b: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """P, G, eps and the eight weights at nn.Linear's init scale; W1h and Wz as column slices
    of wider matrices, as the model passes them."""
    g = torch.Generator().manual_seed(seed)

    def lin(o: int, i: int, cols: int | None = None) -> torch.Tensor:
        return (torch.rand(o, cols or i, generator=g) * 2 - 1) / i ** 0.5

    w1h = lin(H1, D, D + 30).to(DEVICE).requires_grad_()
    wz = lin(3 * D, S, S + 14).to(DEVICE).requires_grad_()
    ws = [w1h[:, :D], lin(H1, H1), lin(1, H1)[0], lin(2 * S, H1), lin(1, H1, 2 * S)[0],
          wz[:, :S], lin(3 * D, D), lin(1, D, 3 * D)[0]]
    ws = [w if w.requires_grad else w.to(DEVICE).requires_grad_() for w in ws]
    p = (torch.randn(k, b, H1, generator=g) * 0.7).to(DEVICE).requires_grad_()
    gg = (torch.randn(k, b, 3 * D, generator=g) * 0.7).to(DEVICE).requires_grad_()
    eps = torch.randn(k, b, S, generator=g).to(DEVICE)
    return p, gg, eps, *ws


def _run(fn, p, g, eps, *ws, seed: int = 5):  # noqa: ANN001, ANN202
    """Outputs and the gradients of a loss with random (nonzero) weights on all four outputs."""
    outs = fn(p, g, eps, *ws)
    gen = torch.Generator().manual_seed(seed)
    loss = sum((o * torch.randn(o.shape, generator=gen).to(o.device)).sum() for o in outs)
    grads = torch.autograd.grad(loss, [p, g, *ws])
    return [o.detach() for o in outs], list(grads)


def _torch(p, g, eps, *ws):  # noqa: ANN001, ANN202
    return BeliefRecursion.apply(p, g, eps, 0.1, *ws)


def _triton(p, g, eps, *ws):  # noqa: ANN001, ANN202
    return TritonBeliefRecursion.apply(p, g, eps, 0.1, *ws)


def _reference(p, g, eps, *ws):  # noqa: ANN001, ANN202
    return reference_recursion(p, g, eps, RecursionWeights(*ws), 0.1)


NAMES = ["hs", "qm", "qs", "z", "dP", "dG", "dW1h", "dW2", "db2", "dW3", "db3", "dWz", "dWhh",
         "dbhh"]


def _assert_equal(new: list[torch.Tensor], ref: list[torch.Tensor]) -> None:
    """Equal to float32 rounding: rtol 1e-5 and atol 2e-6 of the tensor's largest value."""
    assert len(new) == len(ref) == len(NAMES)
    for name, a, r in zip(NAMES, new, ref):
        assert a.shape == r.shape, name
        scale = float(r.abs().max())
        assert scale > 0 and float((r != 0).float().mean()) > 0.5, name  # not vacuous
        torch.testing.assert_close(a, r, rtol=1e-5, atol=2e-6 * scale, msg=name)


@pytest.mark.parametrize(("k", "b", "block_b"), [(56, 32, "32"), (3, 5, "16")])
def test_triton_recursion_equals_the_torch_loop(k: int, b: int, block_b: str,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DLO_DATA_TRITON_BLOCK_B", block_b)
    x = _inputs(k, b)
    out_t, grad_t = _run(_torch, *x)
    out_n, grad_n = _run(_triton, *x)
    _assert_equal(out_n + grad_n, out_t + grad_t)
    if k < 10:  # the plain autograd loop too (slow at K = 56)
        out_r, grad_r = _run(_reference, *x)
        _assert_equal(out_n + grad_n, out_r + grad_r)


def test_the_comparison_sees_a_small_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """A kernel off by a relative 1e-4 in one input (the noise) fails the comparison above."""
    monkeypatch.setenv("DLO_DATA_TRITON_BLOCK_B", "16")
    p, g, eps, *ws = _inputs(3, 5)
    ref = sum(_run(_torch, p, g, eps, *ws), [])
    wrong = sum(_run(_triton, p, g, eps * (1 + 1e-4), *ws), [])
    with pytest.raises(AssertionError):
        _assert_equal(wrong, ref)
    _assert_equal(sum(_run(_triton, p, g, eps, *ws), []), ref)


def test_the_model_trains_through_the_triton_recursion(monkeypatch: pytest.MonkeyPatch) -> None:
    """ForwardDLO's loss and every parameter's gradient with the Triton loops chosen by
    `belief_recursion` (strided weight views, transposed upstream gradients) equal the torch
    loop's."""
    torch.manual_seed(0)
    m = ForwardDLO().to(DEVICE)
    m.set_normalization(Normalization([0.35, 0.0, 0.005], 0.2, 0.005))
    gen = torch.Generator().manual_seed(2)
    b, k = 3, 4
    walk = torch.cumsum(torch.randn(b, k + 1, 70, 3, generator=gen) * 2e-3, 1)
    line = torch.stack([torch.arange(70) * 0.01, torch.zeros(70), torch.full((70,), 0.005)], -1)
    x = {"states": (line + walk * torch.tensor([1.0, 1.0, 0.0])).float(),
         "active": torch.rand(b, k, 2, generator=gen) < 0.6,
         "index": torch.randint(0, 70, (b, k, 2), generator=gen),
         "delta": (torch.rand(b, k, 2, 2, generator=gen) - 0.5) * 0.06,
         "mask": torch.ones(b, k, dtype=torch.bool)}
    x = {n: v.to(DEVICE) for n, v in x.items()}
    results = []
    for mode in ("0", "interpret" if INTERPRET else "1"):
        monkeypatch.setenv(TRITON_ENV, mode)
        m.zero_grad()
        torch.manual_seed(1)
        loss, _, _ = m.loss(x["states"], x["active"], x["index"], x["delta"], 0.7,
                            mask=x["mask"])
        loss.backward()
        results.append((float(loss.detach()), {n: q.grad.clone() for n, q in m.named_parameters()}))
    (l0, g0), (l1, g1) = results
    assert l1 == pytest.approx(l0, rel=1e-5)
    for name, ref in g0.items():
        scale = float(ref.abs().max())
        assert scale > 0, name
        torch.testing.assert_close(g1[name], ref, rtol=1e-4, atol=1e-5 * scale, msg=name)


def test_belief_recursion_picks_the_triton_loops(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(TRITON_ENV, "interpret" if INTERPRET else "1")
    monkeypatch.setenv("DLO_DATA_TRITON_BLOCK_B", "16")
    p, g, eps, *ws = _inputs(2, 3)
    hs, *_ = belief_recursion(p, g, eps, RecursionWeights(*ws), 0.1)
    assert "TritonBeliefRecursion" in type(hs.grad_fn).__name__
    monkeypatch.setenv(TRITON_ENV, "0")
    hs, *_ = belief_recursion(p, g, eps, RecursionWeights(*ws), 0.1)
    assert "TritonBeliefRecursion" not in type(hs.grad_fn).__name__


def test_the_first_use_self_test_passes_and_catches_a_wrong_or_broken_kernel(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """What the trainer runs before it picks the Triton loops by itself (on CUDA)."""
    import dlo_data.models.belief as belief
    import dlo_data.models.belief_triton as bt

    monkeypatch.setenv("DLO_DATA_TRITON_BLOCK_B", "16")
    p, g, eps, *ws = _inputs(3, 5)
    monkeypatch.setattr(belief, "_VERIFIED", {})
    assert belief.triton_self_test(p, tuple(ws), 0.1) is None
    assert list(belief._VERIFIED.values()) == [None]  # cached: checked once per configuration

    real = bt.forward_kernel

    def off_by_1e3(*args, **kw):  # noqa: ANN002, ANN003, ANN202
        hs, *rest = real(*args, **kw)
        return (hs * (1 + 1e-3), *rest)

    monkeypatch.setattr(belief, "_VERIFIED", {})
    monkeypatch.setattr(bt, "forward_kernel", off_by_1e3)
    err = belief.triton_self_test(p, tuple(ws), 0.1)
    assert err is not None and "differs from the torch loop" in err

    def broken(*args, **kw):  # noqa: ANN002, ANN003, ANN202
        raise RuntimeError("out of resources: shared memory")

    monkeypatch.setattr(belief, "_VERIFIED", {})
    monkeypatch.setattr(bt, "forward_kernel", broken)
    assert belief.triton_self_test(p, tuple(ws), 0.1) == (
        "RuntimeError: out of resources: shared memory")
