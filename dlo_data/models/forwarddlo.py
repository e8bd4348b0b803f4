"""ForwardDLO (paper Sec. IV-B, Table II): an RSSM belief read out by one shared per-segment MLP.

One step grounds the belief on the current state (posterior), advances it under the action (GRU,
then the prior), decodes one displacement per segment with the shared decoder g and adds it to
the state. Rollouts feed each prediction back as the next state to ground on, so they never leave
the state space. The reconstruction head exists only for the training loss (Eq. 7).

The paper does not list the widths of the action inputs. Table II's counts pin them down: with
two hidden layers of 160 in the prior, posterior and reconstruction heads and three in g, the
counts 369,973 / 289,763 / 80,210 are met exactly by a 14-wide GRU action input and a 10-wide phi
(`layout="table2"`, the default): per hand the raw command (a, i/N, dx, dy) plus the commanded
target (x, y, z) for the GRU, and phi of Eq. 6 with the planar target. `layout="loaders"` feeds
the raw command alone (8) and the loaders' full phi (12): 1,408 fewer parameters.

Units: the model sees positions centred and scaled by dataset statistics stored as buffers, so a
checkpoint carries its own normalisation; it takes and returns metres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import torch
from torch import nn
from torch.nn import functional as F

from dlo_data.models.belief import RecursionWeights, belief_recursion
from dlo_data.torch_data.features import command_vector, grasp_targets
from dlo_data.torch_data.features import phi as phi_features

DELTA_SCALE = 0.03  # metres: the action law's largest |delta|, so command deltas are O(1)
_PHI_KEEP_TABLE2 = (0, 1, 3, 4, 5, 6, 7, 9, 10, 11)  # the loaders' phi minus both target z


@dataclass(frozen=True)
class ForwardDLOConfig:
    """Table II sizes; `head_layers`/`dec_layers` count hidden layers (see module docstring)."""

    n_segments: int = 70
    deter: int = 96
    stoch: int = 32
    head_width: int = 160
    head_layers: int = 2
    embed: int = 160
    dec_width: int = 160
    dec_layers: int = 3
    tau: float = 5.0
    layout: Literal["table2", "loaders"] = "table2"
    min_std: float = 0.1

    @property
    def action_dim(self) -> int:
        return 14 if self.layout == "table2" else 8

    @property
    def phi_dim(self) -> int:
        return 10 if self.layout == "table2" else 12

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ForwardDLOConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


@dataclass
class Normalization:
    """Affine position statistics (metres) of the training data."""

    pos_mean: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    pos_scale: float = 0.1
    disp_scale: float = 0.003


def _mlp(inp: int, width: int, hidden: int, out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = inp
    for _ in range(hidden):
        layers += [nn.Linear(d, width), nn.ELU()]
        d = width
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


def _gaussian(out: torch.Tensor, min_std: float) -> tuple[torch.Tensor, torch.Tensor]:
    mean, raw = out.chunk(2, dim=-1)
    return mean, F.softplus(raw) + min_std


def kl_diag_normal(
    qm: torch.Tensor, qs: torch.Tensor, pm: torch.Tensor, ps: torch.Tensor
) -> torch.Tensor:
    """KL(q || p) of diagonal Gaussians, summed over the last dim."""
    var_ratio = (qs / ps) ** 2
    t = ((qm - pm) / ps) ** 2
    return 0.5 * (var_ratio + t - 1.0 - torch.log(var_ratio)).sum(-1)


class SegmentDecoder(nn.Module):
    """g(h, z, e_i, s_i, phi_i): one MLP with shared weights, evaluated at every segment.

    The first layer is one Linear over the concatenated input (so the parameter count is the
    textbook one) but is applied in three parts: the belief once per rope, the embeddings once
    per call, only the 3 + phi per-segment inputs per segment. Same function, ~3x fewer FLOPs.
    """

    def __init__(self, belief: int, embed: int, local: int, width: int, hidden: int) -> None:
        super().__init__()
        self.belief, self.embed, self.local = belief, embed, local
        self.first = nn.Linear(belief + embed + local, width)
        rest: list[nn.Module] = [nn.ELU()]
        for _ in range(hidden - 1):
            rest += [nn.Linear(width, width), nn.ELU()]
        rest.append(nn.Linear(width, 3))
        self.rest = nn.Sequential(*rest)

    def forward(self, hz: torch.Tensor, emb: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """hz (B, belief), emb (N, embed), local (B, N, local) -> (B, N, 3)."""
        w = self.first.weight
        b, e = self.belief, self.belief + self.embed
        base = F.linear(hz, w[:, :b], self.first.bias)[:, None, :] + F.linear(emb, w[:, b:e])
        # the per-segment part added inside the matmul (addmm): one pass over the (B, N, width)
        # activations fewer each way than a matmul then an add
        x = torch.addmm(base.view(-1, base.shape[-1]), local.reshape(-1, local.shape[-1]),
                        w[:, e:].t())
        return self.rest(x).view(*local.shape[:-1], 3)


@dataclass
class StepOutput:
    """Per-step training terms, each (B,), and the predicted next state (B, N, 3) in metres."""

    rec: torch.Tensor
    pred: torch.Tensor
    kl: torch.Tensor
    next_state: torch.Tensor


class ForwardDLO(nn.Module):
    """The model of Sec. IV-B. Inputs and outputs are in metres; see `rollout` and `step`."""

    def __init__(self, config: ForwardDLOConfig | None = None) -> None:
        super().__init__()
        c = self.config = config or ForwardDLOConfig()
        if c.layout not in ("table2", "loaders"):
            raise ValueError(f"layout must be 'table2' or 'loaders', not {c.layout!r}")
        n3 = 3 * c.n_segments
        self.gru = nn.GRUCell(c.stoch + c.action_dim, c.deter)
        self.prior_head = _mlp(c.deter, c.head_width, c.head_layers, 2 * c.stoch)
        self.posterior_head = _mlp(c.deter + n3, c.head_width, c.head_layers, 2 * c.stoch)
        self.segment_embedding = nn.Embedding(c.n_segments, c.embed)
        self.decoder = SegmentDecoder(c.deter + c.stoch, c.embed, 3 + c.phi_dim, c.dec_width,
                                      c.dec_layers)
        self.reconstruction = _mlp(c.deter + c.stoch, c.head_width, c.head_layers, n3)
        self.register_buffer("pos_mean", torch.zeros(3))
        self.register_buffer("pos_scale", torch.tensor(0.1))
        self.register_buffer("disp_scale", torch.tensor(0.003))
        self.register_buffer("phi_keep", torch.tensor(_PHI_KEEP_TABLE2), persistent=False)

    #: True: the belief recursion runs as the plain autograd loop (the reference the fused
    #: backward of `dlo_data.models.belief` is checked against); not saved in checkpoints
    reference_recursion: bool = False

    # -- bookkeeping ------------------------------------------------------------------------
    def set_normalization(self, norm: Normalization) -> None:
        with torch.no_grad():
            self.pos_mean.copy_(torch.tensor(norm.pos_mean))
            self.pos_scale.fill_(float(norm.pos_scale))
            self.disp_scale.fill_(float(norm.disp_scale))

    def normalization(self) -> Normalization:
        return Normalization([float(v) for v in self.pos_mean], float(self.pos_scale),
                             float(self.disp_scale))

    def param_counts(self) -> dict[str, int]:
        """total, active (used at inference) and reconstruction (training only)."""
        total = sum(p.numel() for p in self.parameters())
        rec = sum(p.numel() for p in self.reconstruction.parameters())
        return {"total": total, "active": total - rec, "reconstruction": rec}

    # -- pieces -----------------------------------------------------------------------------
    def _norm(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.pos_mean) / self.pos_scale

    def action_inputs(
        self, s: torch.Tensor, active: torch.Tensor, index: torch.Tensor, delta: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """GRU action input u (B, action_dim) and phi (B, N, phi_dim) from s_t and u_t.

        The target is the grasped segment of *this* state moved by delta, so in a rollout the
        commanded drag is re-applied to the predicted rope (Sec. V-A).
        """
        c = self.config
        act = active.to(s.dtype)[..., None]
        # indices clamped to 0..N-1 (stored data is validated to lie there), so phi needs no
        # range check that would wait on the host inside a captured training step
        index = index.clamp(0, c.n_segments - 1)
        target = (self._norm(grasp_targets(s, index, delta, active)) * act)  # idle hand: 0
        ph = phi_features(target, index, active, n_segments=c.n_segments, tau=c.tau,
                          check_range=False)
        cmd = command_vector(active, index.to(s.dtype) / c.n_segments, delta / DELTA_SCALE)
        if c.layout == "table2":
            ph = ph.index_select(-1, self.phi_keep)
            cmd = torch.cat([cmd, target], dim=-1)
        return cmd.flatten(-2), ph

    def _recursion_weights(self) -> RecursionWeights:
        first, second, third = (self.posterior_head[i] for i in (0, 2, 4))
        return RecursionWeights(
            w1h=first.weight[:, : self.config.deter], w2=second.weight, b2=second.bias,
            w3=third.weight, b3=third.bias, wz=self.gru.weight_ih[:, : self.config.stoch],
            whh=self.gru.weight_hh, bhh=self.gru.bias_hh)

    def prior(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return _gaussian(self.prior_head(h), self.config.min_std)

    def posterior(self, h: torch.Tensor, s_norm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([h, s_norm.flatten(-2)], dim=-1)
        return _gaussian(self.posterior_head(x), self.config.min_std)

    def readout(
        self, h: torch.Tensor, z: torch.Tensor, s_norm: torch.Tensor, ph: torch.Tensor
    ) -> torch.Tensor:
        """Per-segment displacement in units of `disp_scale` (B, N, 3)."""
        local = torch.cat([s_norm, ph], dim=-1)
        return self.decoder(torch.cat([h, z], -1), self.segment_embedding.weight, local)

    def initial(self, batch: int, device: torch.device | str | None = None) -> torch.Tensor:
        """h_0: the belief before anything was seen."""
        return torch.zeros(batch, self.config.deter, device=device or self.pos_mean.device)

    # -- training ---------------------------------------------------------------------------
    def filter(
        self,
        states: torch.Tensor,
        active: torch.Tensor,
        index: torch.Tensor,
        delta: torch.Tensor,
        *,
        sample: bool = True,
    ) -> StepOutput:
        """Filter a window on its true states and score every step (Eq. 7 terms, (B, K) each).

        states (B, K+1, N, 3), active (B, K, 2), index (B, K, 2), delta (B, K, 2, 2). With
        `sample=False` latents are the means (validation); predictions are one step each.
        """
        bsz, k = active.shape[:2]
        c = self.config
        s_t = states[:, :k]
        sn = self._norm(s_t)
        # teacher forcing: the action inputs and the readouts depend on the true s_t only, so
        # only the belief recursion runs step by step; the rest is one batched call each. The
        # data's parts of the posterior's first layer and of the GRU's input gates are batched
        # too (time-major for the loop), and the noise is drawn for all steps at once.
        u, ph = self.action_inputs(s_t, active, index, delta)
        first = self.posterior_head[0]
        p = F.linear(sn.flatten(-2), first.weight[:, c.deter:], first.bias).transpose(0, 1)
        g = F.linear(u, self.gru.weight_ih[:, c.stoch:], self.gru.bias_ih).transpose(0, 1)
        eps = (torch.randn(k, bsz, c.stoch, device=states.device, dtype=states.dtype) if sample
               else states.new_zeros(k, bsz, c.stoch))
        hs, qm, qs, z = belief_recursion(p, g, eps, self._recursion_weights(), c.min_std,
                                         reference=self.reference_recursion)
        hh = hs.transpose(0, 1)  # (B, K+1, deter): h_0 .. h_K
        qm, qs, z = qm.transpose(0, 1), qs.transpose(0, 1), z.transpose(0, 1)
        pm, ps = self.prior(hh)
        kl = kl_diag_normal(qm, qs, pm[:, :k], ps[:, :k])  # KL(q(z_t|h_t,s_t) || p(z_t|h_t))
        rec = (self.reconstruction(torch.cat([hh[:, :k], z], -1)) - sn.flatten(-2)).pow(2).sum(-1)
        zt = pm[:, 1:] + ps[:, 1:] * torch.randn_like(ps[:, 1:]) if sample else pm[:, 1:]
        d_hat = self.readout(hh[:, 1:].flatten(0, 1), zt.flatten(0, 1), sn.flatten(0, 1),
                             ph.flatten(0, 1)).view_as(s_t)
        d_true = (states[:, 1:] - s_t) / self.disp_scale
        pred = (d_hat - d_true).pow(2).sum((-1, -2))
        return StepOutput(rec, pred, kl, s_t + d_hat * self.disp_scale)

    def loss(
        self,
        states: torch.Tensor,
        active: torch.Tensor,
        index: torch.Tensor,
        delta: torch.Tensor,
        beta: float,
        mask: torch.Tensor | None = None,
        *,
        sample: bool = True,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], StepOutput]:
        """Eq. 7 averaged over batch and valid steps (`mask` (B, K)); normalised units.

        Reconstruction in units of `pos_scale`, prediction in units of `disp_scale`, both summed
        over the 3N coordinates as the squared norms of Eq. 7; KL summed over the latent.
        """
        out = self.filter(states, active, index, delta, sample=sample)
        if mask is None:
            rec, pred, kl = out.rec.mean(), out.pred.mean(), out.kl.mean()
        else:
            w = mask.to(out.pred.dtype)
            n = w.sum().clamp(min=1.0)
            rec, pred, kl = ((x * w).sum() / n for x in (out.rec, out.pred, out.kl))
        total = rec + pred + beta * kl
        parts = {"loss": total.detach(), "rec": rec.detach(), "pred": pred.detach(),
                 "kl": kl.detach()}
        return total, parts, out

    # -- inference --------------------------------------------------------------------------
    def step(
        self,
        h: torch.Tensor,
        s: torch.Tensor,
        active: torch.Tensor,
        index: torch.Tensor,
        delta: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(h_t, s_t, u_t) -> (h_t+1, s_t+1): ground on s_t, advance, read out (mean latents)."""
        sn = self._norm(s)
        z, _ = self.posterior(h, sn)
        u, ph = self.action_inputs(s, active, index, delta)
        h = self.gru(torch.cat([z, u], -1), h)
        zt, _ = self.prior(h)
        return h, s + self.readout(h, zt, sn, ph) * self.disp_scale

    def rollout(
        self, s0: torch.Tensor, active: torch.Tensor, index: torch.Tensor, delta: torch.Tensor
    ) -> torch.Tensor:
        """Open loop from s0 (B, N, 3) under H actions -> (B, H+1, N, 3); no later truth used."""
        h = self.initial(s0.shape[0], s0.device)
        out, s = [s0], s0
        for t in range(active.shape[1]):
            h, s = self.step(h, s, active[:, t], index[:, t], delta[:, t])
            out.append(s)
        return torch.stack(out, 1)


def save_model(model: ForwardDLO) -> dict[str, Any]:
    """A self-describing payload: config, normalisation and weights."""
    return {"config": model.config.to_dict(), "state_dict": model.state_dict()}


def load_model(payload: dict[str, Any], device: str | torch.device = "cpu") -> ForwardDLO:
    model = ForwardDLO(ForwardDLOConfig.from_dict(payload["config"]))
    model.load_state_dict(payload["state_dict"])
    return model.to(device)
