"""ForwardDLO: Table II sizes, the inference contract (re-grounding, re-applied drags), and that
a few hundred training steps on learnable data beat the zero-order hold on held-out episodes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from model_fixtures import one_thread_and_private_cache, write_fixture_dataset

from dlo_data.models.forwarddlo import ForwardDLO, ForwardDLOConfig
from dlo_data.models.train import (
    Batches,
    TrainConfig,
    one_step_rmse,
    train,
    window_dataset,
)

_one_thread_and_private_cache = pytest.fixture(autouse=True, scope="module")(
    one_thread_and_private_cache
)


@pytest.fixture(scope="module")
def rope_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fixture_dataset(tmp_path_factory.mktemp("fixture") / "ds", episodes=60, t=20)


def _actions(b: int, k: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    active = torch.rand(b, k, 2, generator=g) < 0.6
    active[..., 0] |= ~active[..., 1]
    index = torch.randint(0, 70, (b, k, 2), generator=g) * active
    delta = (torch.rand(b, k, 2, 2, generator=g) - 0.5) * 0.04 * active[..., None]
    return active, index, delta


def test_parameter_counts_match_table_ii() -> None:
    assert ForwardDLO().param_counts() == {
        "total": 369_973, "active": 289_763, "reconstruction": 80_210}
    # the loaders' encodings: 8-wide raw command, 12-wide phi -> 6*288 - 2*160 fewer
    loaders = ForwardDLO(ForwardDLOConfig(layout="loaders")).param_counts()
    assert loaders["total"] == 369_973 - 1_408 and loaders["reconstruction"] == 80_210


def test_rollout_regrounds_on_its_own_prediction_and_reapplies_the_drag() -> None:
    torch.manual_seed(0)
    model = ForwardDLO().eval()
    s0 = torch.randn(3, 70, 3) * 0.1
    active, index, delta = _actions(3, 4)
    with torch.no_grad():
        roll = model.rollout(s0, active, index, delta)
        h, s, manual = model.initial(3), s0, [s0]
        for t in range(4):
            h, s = model.step(h, s, active[:, t], index[:, t], delta[:, t])
            manual.append(s)
    assert roll.shape == (3, 5, 70, 3)
    torch.testing.assert_close(roll, torch.stack(manual, 1))
    # the action inputs come from the state they are applied to: another rope, other targets
    u_a, phi_a = model.action_inputs(s0, active[:, 0], index[:, 0], delta[:, 0])
    u_b, phi_b = model.action_inputs(s0 + 0.05, active[:, 0], index[:, 0], delta[:, 0])
    assert not torch.allclose(phi_a, phi_b) and not torch.allclose(u_a, u_b)


def test_teacher_forced_filter_equals_stepping_on_the_true_states() -> None:
    """Training scores exactly what inference computes when it grounds on observations."""
    torch.manual_seed(0)
    model = ForwardDLO().eval()
    states = torch.randn(2, 5, 70, 3) * 0.1
    active, index, delta = _actions(2, 4, seed=1)
    with torch.no_grad():
        out = model.filter(states, active, index, delta, sample=False)
        h, ref = model.initial(2), []
        for t in range(4):
            h, nxt = model.step(h, states[:, t], active[:, t], index[:, t], delta[:, t])
            ref.append(nxt)
    torch.testing.assert_close(out.next_state, torch.stack(ref, 1), rtol=0, atol=1e-6)


def test_idle_hand_contributes_nothing() -> None:
    model = ForwardDLO()
    s = torch.randn(1, 70, 3) * 0.1
    active = torch.tensor([[True, False]])
    u, ph = model.action_inputs(s, active, torch.tensor([[10, 0]]),
                                torch.tensor([[[0.01, 0.0], [0.0, 0.0]]]))
    assert ph.shape == (1, 70, 10) and u.shape == (1, 14)
    assert torch.all(ph[..., 5:] == 0) and torch.all(u.view(1, 2, 7)[:, 1] == 0)
    assert ph[0, 10, 3] == pytest.approx(1.0)  # proximity exp(0) at the grasped segment


def test_training_beats_zero_order_hold_on_held_out_episodes(rope_data: Path,
                                                             tmp_path: Path) -> None:
    cfg = TrainConfig(epochs=100, batch_size=32, window=2, max_steps=300, beta_epochs=1.0,
                      log_every=50)
    result = train(rope_data, tmp_path / "run", cfg, progress=False)
    assert result["stop"] == "max_steps" and result["step"] == 300
    zoh, learned = result["val_zoh_mm"], result["val_rmse_mm"]
    assert result["val_transitions"] > 100  # held-out episodes, not the training ones
    # the same network before training does not beat the hold: the assertion below can fail
    untrained = ForwardDLO()
    val = window_dataset(rope_data, torch.load(tmp_path / "run" / "last.pt",
                                               weights_only=False)["split"]["val"], 2)
    from dlo_data.models.train import normalization_of

    untrained.set_normalization(normalization_of(val))
    before = one_step_rmse(untrained, Batches(val, 64, torch.device("cpu"), shuffle=False,
                                              seed=0))
    assert before["val_rmse_mm"] > zoh
    assert learned < 0.85 * zoh, (learned, zoh)
    log = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(log) >= 1 + 300 // 50


def test_resume_continues_bit_for_bit(rope_data: Path, tmp_path: Path) -> None:
    from dlo_data.errors import DloDataError

    cfg = dict(epochs=3, batch_size=8, window=2, log_every=1000)
    straight = train(rope_data, tmp_path / "a", TrainConfig(**cfg, max_steps=12), progress=False)
    train(rope_data, tmp_path / "b", TrainConfig(**cfg, max_steps=5), progress=False)
    with pytest.raises(DloDataError, match="--resume"):
        train(rope_data, tmp_path / "b", TrainConfig(**cfg, max_steps=12), progress=False)
    resumed = train(rope_data, tmp_path / "b", TrainConfig(**cfg, max_steps=12), resume=True,
                    progress=False)
    assert resumed["step"] == straight["step"] == 12
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["model"]["state_dict"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)["model"]["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    assert resumed["val_rmse_mm"] == pytest.approx(straight["val_rmse_mm"])


def test_masked_padding_does_not_change_the_loss() -> None:
    torch.manual_seed(1)
    model = ForwardDLO()
    states = torch.randn(2, 4, 70, 3) * 0.1
    active, index, delta = _actions(2, 3)
    mask = torch.ones(2, 3, dtype=torch.bool)
    _, full, _ = model.loss(states, active, index, delta, 0.5, mask=mask, sample=False)
    pad = torch.cat([states, states[:, -1:]], 1)
    pa = torch.cat([active, torch.zeros(2, 1, 2, dtype=torch.bool)], 1)
    pi = torch.cat([index, torch.zeros(2, 1, 2, dtype=index.dtype)], 1)
    pd = torch.cat([delta, torch.zeros(2, 1, 2, 2)], 1)
    _, padded, _ = model.loss(pad, pa, pi, pd, 0.5, sample=False, mask=torch.cat(
        [mask, torch.zeros(2, 1, dtype=torch.bool)], 1))
    for k in full:
        assert float(padded[k]) == pytest.approx(float(full[k]), rel=1e-5), k


def test_fixture_is_valid_rope_data(rope_data: Path) -> None:
    from dlo_data import open_dataset

    ds = open_dataset(rope_data)
    e = ds.episode(int(ds.episode_ids[0]))
    spacing = np.linalg.norm(np.diff(e.states, axis=1), axis=-1)
    assert np.allclose(spacing, 0.01, atol=1e-5)
    moved = np.abs(np.diff(e.states, axis=0)).max()
    assert 0.004 < moved < 0.031  # the grasped segment moves by |delta| in [5, 30] mm
