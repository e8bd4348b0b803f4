"""One ForwardDLO optimisation step, eager or as a replayed CUDA graph.

Why a graph: a training step is a few thousand small kernels (the belief recursion runs its
~56 steps one after the other), so on a GPU the host's launch overhead, not arithmetic, sets
the pace. Captured once and replayed, the whole step (forward, backward, gradient clip, Adam)
costs one launch. What capture needs, and this class provides: static shapes (every batch is
copied into the same buffers; a short last batch is padded with masked rows, which leaves the
loss and every gradient unchanged), an optimizer whose state lives on the device
(`Adam(capturable=True)`), beta as a device tensor, and no host synchronisation in the step
(`dlo_data.models.belief`, `phi(check_range=False)`).

The graph is captured after a few eager warm-up steps on a side stream (as torch requires);
every step, warm-up and capture included, trains on a real batch, so a graphed run takes the
same number of optimisation steps as an eager one.
"""

from __future__ import annotations

from typing import Literal

import torch

from dlo_data.models.forwarddlo import ForwardDLO

Batch = dict[str, torch.Tensor]
StepMode = Literal["auto", "eager", "graph"]
STEP_MODES = ("auto", "eager", "graph")
Precision = Literal["fp32", "tf32", "bf16"]
PRECISIONS = ("fp32", "tf32", "bf16")
BATCH_KEYS = ("states", "active", "index", "delta", "mask")
WARMUP_STEPS = 3


def resolve_mode(mode: str, device: torch.device) -> Literal["eager", "graph"]:
    """'auto' is a graph on CUDA and eager elsewhere; 'graph' off CUDA is an error."""
    if mode not in STEP_MODES:
        raise ValueError(f"step mode must be auto, eager or graph, not {mode!r}")
    if mode == "graph" and device.type != "cuda":
        raise ValueError("a CUDA-graph training step needs a CUDA device")
    if mode == "auto":
        return "graph" if device.type == "cuda" else "eager"
    return mode  # type: ignore[return-value]


def make_optimizer(model: ForwardDLO, lr: float, mode: str) -> torch.optim.Adam:
    """Adam; capturable (its step counters on the device) when the step is a graph."""
    return torch.optim.Adam(model.parameters(), lr=lr, capturable=mode == "graph")


class TrainStep:
    """`step(batch, beta)` -> the loss parts (device tensors, valid until the next call)."""

    def __init__(self, model: ForwardDLO, opt: torch.optim.Optimizer, grad_clip: float,
                 mode: Literal["eager", "graph"], batch_size: int,
                 precision: Precision = "fp32") -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, not "
                             f"{precision!r}")
        self.model, self.opt, self.grad_clip, self.mode = model, opt, grad_clip, mode
        self.precision = precision
        self._autocast = precision == "bf16" and next(model.parameters()).is_cuda
        self.batch_size = batch_size
        self.steps = 0
        self._graph: torch.cuda.CUDAGraph | None = None
        self._static: Batch = {}
        self._beta: torch.Tensor | None = None
        self._parts: dict[str, torch.Tensor] = {}
        self._side: torch.cuda.Stream | None = None

    def _eager(self, b: Batch, beta: float | torch.Tensor) -> dict[str, torch.Tensor]:
        # tf32: every matmul (backward too) on TF32 tensor cores; bf16: the forward's batched
        # heads and decoder under bf16 autocast, the belief recursion, weights and Adam in fp32
        matmul = torch.backends.cuda.matmul
        saved, matmul.allow_tf32 = matmul.allow_tf32, self.precision != "fp32"
        try:
            with torch.autocast("cuda", torch.bfloat16, enabled=self._autocast):
                loss, parts, _ = self.model.loss(b["states"], b["active"], b["index"],
                                                 b["delta"], beta, mask=b["mask"])
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if self.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
            self.opt.step()
        finally:
            matmul.allow_tf32 = saved
        return parts

    def _fill(self, b: Batch) -> None:
        """Copy a batch into the static buffers (allocated on first use), padding short ones."""
        n = b["states"].shape[0]
        if not self._static:
            for k in BATCH_KEYS:
                v = b[k]
                self._static[k] = torch.zeros((self.batch_size, *v.shape[1:]), dtype=v.dtype,
                                              device=v.device)
            self._beta = torch.zeros((), device=b["states"].device)
        for k in BATCH_KEYS:
            dst = self._static[k]
            if b[k].shape[1:] != dst.shape[1:]:
                raise ValueError(f"batch field {k} changed shape from {tuple(dst.shape[1:])} to "
                                 f"{tuple(b[k].shape[1:])}: a CUDA-graph step needs fixed "
                                 "windows (window 0 pads every episode to the longest)")
            dst[:n].copy_(b[k], non_blocking=True)
            if n < self.batch_size:  # masked rows: zero weight in the loss, zero gradients
                dst[n:].zero_()

    def __call__(self, b: Batch, beta: float) -> dict[str, torch.Tensor]:
        self.steps += 1
        if self.mode == "eager":
            return self._eager(b, beta)
        self._fill(b)
        assert self._beta is not None
        self._beta.fill_(beta)
        if self._graph is not None:
            self._graph.replay()
            return self._parts
        if self._side is None:
            self._side = torch.cuda.Stream()
            self._side.wait_stream(torch.cuda.current_stream())
        if self.steps <= WARMUP_STEPS:  # warm-up: real steps, on a side stream as capture needs
            with torch.cuda.stream(self._side):
                parts = self._eager(self._static, self._beta)
            torch.cuda.current_stream().wait_stream(self._side)
            return parts
        torch.cuda.current_stream().wait_stream(self._side)
        graph = torch.cuda.CUDAGraph()
        self.opt.zero_grad(set_to_none=True)
        with torch.cuda.graph(graph):
            self._parts = self._eager(self._static, self._beta)
        self._graph = graph
        graph.replay()  # capture records the step without running it: run it now
        return self._parts
