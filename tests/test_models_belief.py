"""The belief recursion's hand-written backward against autograd through the plain loop, and the
trainer step's static-batch padding (masked rows change neither loss nor gradients)."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from dlo_data.models.belief import (  # noqa: E402
    TRITON_ENV,
    RecursionWeights,
    belief_recursion,
    reference_recursion,
    use_triton,
)
from dlo_data.models.forwarddlo import ForwardDLO, Normalization  # noqa: E402
from dlo_data.models.train_step import TrainStep, make_optimizer, resolve_mode  # noqa: E402


def _batch(b: int, k: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    walk = torch.cumsum(torch.randn(b, k + 1, 70, 3, generator=g, dtype=torch.float64) * 2e-3, 1)
    line = torch.stack([torch.arange(70) * 0.01, torch.zeros(70), torch.full((70,), 0.005)],
                       -1).double()
    return {"states": line + walk * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64),
            "active": torch.rand(b, k, 2, generator=g) < 0.6,
            "index": torch.randint(0, 70, (b, k, 2), generator=g),
            "delta": (torch.rand(b, k, 2, 2, generator=g, dtype=torch.float64) - 0.5) * 0.06,
            "mask": torch.ones(b, k, dtype=torch.bool)}


def _model() -> ForwardDLO:
    torch.manual_seed(0)
    m = ForwardDLO().double()
    m.set_normalization(Normalization([0.35, 0.0, 0.005], 0.2, 0.005))
    return m


def _loss_and_grads(m: ForwardDLO, x: dict[str, torch.Tensor], reference: bool
                    ) -> tuple[float, dict[str, torch.Tensor]]:
    m.reference_recursion = reference
    m.zero_grad()
    torch.manual_seed(1)
    loss, _, _ = m.loss(x["states"], x["active"], x["index"], x["delta"], 0.7, mask=x["mask"])
    loss.backward()
    return float(loss), {n: p.grad.clone() for n, p in m.named_parameters()
                         if p.grad is not None}


def test_hand_written_backward_equals_autograd_through_the_loop() -> None:
    m, x = _model(), _batch(3, 9)
    x["mask"][1, 6:] = False  # a padded tail too
    loss_ref, g_ref = _loss_and_grads(m, x, reference=True)
    loss_new, g_new = _loss_and_grads(m, x, reference=False)
    assert loss_new == pytest.approx(loss_ref, rel=1e-12)
    assert g_ref.keys() == g_new.keys() and len(g_ref) == len(list(m.parameters()))
    for name, ref in g_ref.items():
        scale = float(ref.abs().max())
        assert scale > 0, name  # every parameter gets a gradient: the check is not vacuous
        assert float((g_new[name] - ref).abs().max()) <= 1e-10 * scale, name


def test_recursion_gradcheck_on_its_own_inputs() -> None:
    torch.manual_seed(3)
    k, b, d, s, h1 = 4, 2, 5, 3, 6
    def t(*shape: int) -> torch.Tensor:
        return (torch.randn(*shape, dtype=torch.float64) * 0.5).requires_grad_()
    w = RecursionWeights(w1h=t(h1, d), w2=t(h1, h1), b2=t(h1), w3=t(2 * s, h1), b3=t(2 * s),
                         wz=t(3 * d, s), whh=t(3 * d, d), bhh=t(3 * d))
    p, g = t(k, b, h1), t(k, b, 3 * d)
    eps = torch.randn(k, b, s, dtype=torch.float64)

    def f(p: torch.Tensor, g: torch.Tensor, *ws: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return belief_recursion(p, g, eps, RecursionWeights(*ws), 0.1)

    assert torch.autograd.gradcheck(f, (p, g, *w.tensors()))
    ref = reference_recursion(p, g, eps, w, 0.1)
    new = f(p, g, *w.tensors())
    for a, c in zip(ref, new):
        assert torch.allclose(a, c, atol=1e-12)


def test_a_padded_short_batch_trains_exactly_like_the_short_batch() -> None:
    """The graph step pads a short last batch with masked rows: same loss, same update."""
    x = _batch(3, 6)
    pad = {k: torch.cat([v, torch.zeros_like(v[:2])]) for k, v in x.items()}
    out = []
    for batch in (x, pad):
        m = _model()
        step = TrainStep(m, make_optimizer(m, 5e-4, "eager"), 100.0, "eager", 5)
        torch.manual_seed(1)
        parts = step(batch, 0.5)
        out.append((float(parts["loss"]), [q.detach().clone() for q in m.parameters()]))
    # the noise of the padded rows is drawn too, so the real rows' noise differs: compare
    # with the mean latents instead, where the masked rows must not matter at all
    assert out[0][0] == pytest.approx(out[1][0], rel=0.2)
    m1, m2 = _model(), _model()
    l1, *_ = m1.loss(x["states"], x["active"], x["index"], x["delta"], 0.5, mask=x["mask"],
                     sample=False)
    l2, *_ = m2.loss(pad["states"], pad["active"], pad["index"], pad["delta"], 0.5,
                     mask=pad["mask"], sample=False)
    assert float(l1) == pytest.approx(float(l2), rel=1e-12)
    l1.backward()
    l2.backward()
    for a, b in zip(m1.parameters(), m2.parameters()):
        assert torch.allclose(a.grad, b.grad, rtol=1e-9, atol=1e-15)


def test_step_modes() -> None:
    assert resolve_mode("auto", torch.device("cpu")) == "eager"
    assert resolve_mode("eager", torch.device("cpu")) == "eager"
    with pytest.raises(ValueError, match="CUDA"):
        resolve_mode("graph", torch.device("cpu"))
    with pytest.raises(ValueError, match="step mode"):
        resolve_mode("fast", torch.device("cpu"))
    m = _model()
    with pytest.raises(ValueError, match="precision"):
        TrainStep(m, make_optimizer(m, 5e-4, "eager"), 1.0, "eager", 4, "fp8")  # type: ignore[arg-type]


def test_the_triton_recursion_is_chosen_only_where_it_can_run(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """CPU tensors take the torch loop unless forced; forcing where impossible is an error,
    and the interpreter mode needs Triton's interpreter (never a default)."""
    x = torch.zeros(2, 3, 4)
    monkeypatch.delenv(TRITON_ENV, raising=False)
    assert not use_triton(x, (x,))
    monkeypatch.setenv(TRITON_ENV, "0")
    assert not use_triton(x, (x,))
    monkeypatch.setenv(TRITON_ENV, "1")
    with pytest.raises(RuntimeError, match="CUDA"):
        use_triton(x, (x,))
    monkeypatch.setenv(TRITON_ENV, "interpret")
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    with pytest.raises(RuntimeError, match="TRITON_INTERPRET"):
        use_triton(x, (x,))
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    with pytest.raises(RuntimeError, match="float32"):
        use_triton(x.double(), (x.double(),))
