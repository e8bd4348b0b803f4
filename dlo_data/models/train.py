"""Train ForwardDLO on K-step windows of a dataset folder (paper Sec. V: Adam 5e-4, batch 32).

A run folder holds `config.json` (what was asked), `last.pt` (weights, optimiser, RNG, position
in the epoch: enough to resume bit-for-bit), `best.pt` (lowest one-step validation RMSE) and
`metrics.jsonl` (one JSON object per logged step and per epoch). The validation episodes are
fixed at the start (the manifest's `splits` if it has train/test, else a seeded 10 %) and stored
in the checkpoint, so `dlo-data eval` scores the same held-out episodes.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dlo_data.errors import DloDataError
from dlo_data.models.forwarddlo import (
    ForwardDLO,
    ForwardDLOConfig,
    Normalization,
    load_model,
    save_model,
)
from dlo_data.models.train_step import TrainStep, make_optimizer, resolve_mode

LAST, BEST, METRICS, CONFIG = "last.pt", "best.pt", "metrics.jsonl", "config.json"
Batch = dict[str, torch.Tensor]


@dataclass
class TrainConfig:
    """Defaults are the paper's (Sec. V): Adam, lr 5e-4, batch 32, 200 epochs, beta 0->1 in 5.

    `window` = 0 trains on whole episodes (filtered step by step, as the paper does); K > 0 on
    every run of K consecutive transitions. `max_steps` counts over the whole run (resumes
    included), `max_minutes` this call only. `train_fraction` < 1 trains on a seeded share of
    the training episodes (nested: 1 % is inside 10 %), with the same held-out episodes, for
    data-scaling curves. `step` picks how each optimisation step runs (`train_step.py`): the
    same arithmetic either way, a captured CUDA graph being ~10x faster on a GPU.
    """

    epochs: int = 200
    batch_size: int = 32
    lr: float = 5e-4
    window: int = 0
    beta_epochs: float = 5.0
    grad_clip: float = 100.0
    val_fraction: float = 0.1
    train_fraction: float = 1.0
    seed: int = 0
    device: str = "cpu"
    max_steps: int | None = None
    max_minutes: float | None = None
    log_every: int = 50
    step: str = "auto"  # auto (a CUDA graph on CUDA, else eager), eager or graph
    precision: str = "tf32"  # CUDA matmuls: tf32, fp32 (exact) or bf16 autocast; CPU: fp32
    model: dict[str, Any] = field(default_factory=lambda: ForwardDLOConfig().to_dict())

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


# -- data ---------------------------------------------------------------------------------------
def split_episodes(path: Path, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """(train ids, validation ids): the manifest's or release's train/test split if present, else
    seeded."""
    from dlo_data.torch_data import ColumnStore

    store = ColumnStore(path)
    ids = [int(e) for e in store.episodes.episode_id]
    splits = store.manifests[0].splits  # a `splits` block or a release's, parsed by the store
    held = next((h for h in ("val", "test") if h in splits), None)
    if held is not None and "train" in splits:
        return ([ids[p] for p in store.select(split="train")],
                [ids[p] for p in store.select(split=held)])
    if len(ids) < 2:
        raise DloDataError("need at least 2 episodes to hold one out for validation",
                           file=str(path))
    rng = np.random.default_rng(seed)
    n_val = min(len(ids) - 1, max(1, int(round(val_fraction * len(ids)))))
    val = sorted(int(x) for x in rng.choice(ids, n_val, replace=False))
    vs = set(val)
    return [e for e in ids if e not in vs], val


def training_share(train_ids: list[int], fraction: float, seed: int) -> list[int]:
    """A seeded share of the training episodes, nested across fractions (one permutation, its
    first n), at least one episode; 1.0 keeps them all."""
    if not 0.0 < fraction <= 1.0:
        raise DloDataError(f"--train-fraction must be in (0, 1], not {fraction}")
    if fraction == 1.0:
        return list(train_ids)
    order = np.random.default_rng([seed, 7919]).permutation(len(train_ids))
    n = max(1, int(round(fraction * len(train_ids))))
    return sorted(int(train_ids[i]) for i in order[:n])


def window_dataset(path: Path, episodes: list[int], window: int) -> Any:
    """Loaders' WindowDataset over `episodes`; window 0 = one padded window per episode."""
    from dlo_data.torch_data import ColumnStore, WindowDataset

    if window > 0:
        return WindowDataset(path, window, episodes=episodes)
    store = ColumnStore(path)
    keep = np.isin(store.episodes.episode_id, episodes)
    longest = int(store.episodes.rows[keep].max()) - 1
    return WindowDataset(path, longest, episodes=episodes, pad=True)


def normalization_of(ds: Any, max_episodes: int = 4096, seed: int = 0) -> Normalization:
    """Position mean/scale and displacement scale over (a seeded sample of) the episodes.

    Accumulated per episode in float64, so memory stays one episode whatever the dataset size.
    """
    t = ds.store.episodes
    sel = np.asarray(ds.episode_positions)
    if len(sel) > max_episodes:
        sel = np.sort(np.random.default_rng(seed).choice(sel, max_episodes, replace=False))
    states = ds.columns().states
    n = 0
    total = np.zeros(3)
    sq = np.zeros(3)
    d_sq, d_n = 0.0, 0
    for a, rows in zip(t.start[sel], t.rows[sel]):
        s = states[int(a) : int(a) + int(rows)].double().numpy()
        total += s.sum((0, 1))
        sq += (s**2).sum((0, 1))
        n += s.shape[0] * s.shape[1]
        d = np.diff(s, axis=0)
        d_sq += float((d**2).sum())
        d_n += d.size
    mean = total / max(n, 1)
    var = sq / max(n, 1) - mean**2
    scale = float(np.sqrt(max(var.mean(), 0.0)))
    return Normalization([float(v) for v in mean], max(scale, 1e-3),
                         max(float(np.sqrt(d_sq / max(d_n, 1))), 1e-4))


class Batches:
    """Seeded batches of a WindowDataset, on `device` (resident there when it fits)."""

    def __init__(self, ds: Any, batch_size: int, device: torch.device, *, shuffle: bool,
                 seed: int) -> None:
        from dlo_data.torch_data import BatchSampler, DeviceDataset, fits_on_device

        self.ds, self.device = ds, device
        self.sampler = BatchSampler(len(ds), batch_size, shuffle=shuffle, seed=seed,
                                    rank=0, world_size=1)
        self.source: Any = ds
        if device.type == "cuda" and fits_on_device(ds, device):
            self.source = DeviceDataset(ds, device)

    def epoch(self, epoch: int, skip: int = 0) -> Iterator[Batch]:
        self.sampler.set_epoch(epoch)
        for i, pos in enumerate(self.sampler):
            if i < skip:
                continue
            b = self.source[pos]
            yield {k: v.to(self.device, non_blocking=True) for k, v in b.items()}

    def __len__(self) -> int:
        return len(self.sampler)


# -- metrics ------------------------------------------------------------------------------------
@torch.no_grad()
def one_step_rmse(model: ForwardDLO, batches: Batches) -> dict[str, float]:
    """Teacher-forced one-step RMSE (mm, pooled over segments and coordinates) vs ZOH."""
    model.eval()
    se_m = se_z = 0.0
    n = 0
    pred_sum = 0.0
    for b in batches.epoch(0):
        out = model.filter(b["states"], b["active"], b["index"], b["delta"], sample=False)
        m = b["mask"].to(out.next_state.dtype)[..., None, None]
        nxt = b["states"][:, 1:]
        se_m += float(((out.next_state - nxt).pow(2) * m).sum())
        se_z += float(((b["states"][:, :-1] - nxt).pow(2) * m).sum())
        pred_sum += float((out.pred * b["mask"]).sum())
        n += int(b["mask"].sum())
    model.train()
    coords = max(n, 1) * model.config.n_segments * 3
    return {"val_rmse_mm": 1000 * math.sqrt(se_m / coords),
            "val_zoh_mm": 1000 * math.sqrt(se_z / coords), "val_pred": pred_sum / max(n, 1),
            "val_transitions": n}


class MetricsLog:
    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, record: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(run: Path, which: str = BEST) -> dict[str, Any]:
    """A run's checkpoint payload; `which` falls back from best to last."""
    path = run / which
    if not path.exists() and which == BEST:
        path = run / LAST
    if not path.exists():
        raise DloDataError("no checkpoint in this run folder (train first)", file=str(run))
    return torch.load(path, map_location="cpu", weights_only=False)


def model_from_run(run: Path, which: str = BEST, device: str = "cpu") -> ForwardDLO:
    return load_model(load_checkpoint(run, which)["model"], device).eval()


# -- the loop -----------------------------------------------------------------------------------
@dataclass
class TrainState:
    epoch: int = 0
    batch_in_epoch: int = 0
    step: int = 0
    elapsed_s: float = 0.0
    best_val_mm: float = float("inf")


def train(
    dataset: str | Path,
    run: str | Path,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
    on_start: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume) a run; returns the last epoch's metrics plus the stop reason."""
    from tqdm import tqdm

    dataset, run = Path(dataset), Path(run)
    cfg = config or TrainConfig()
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise DloDataError("--device cuda asked for, but torch sees no CUDA device")
    if run.exists() and not run.is_dir():
        raise DloDataError(f"--out {run} is a file, not a run folder")
    ckpt = None
    if (run / LAST).exists():
        if not resume:
            raise DloDataError("run folder already holds a checkpoint; pass --resume to continue "
                               "it or choose another --out", file=str(run))
        # on the CPU: RNG states must stay CPU tensors; the model and optimiser move below
        ckpt = torch.load(run / LAST, map_location="cpu", weights_only=False)
        saved = TrainConfig.from_dict(ckpt["train_config"])
        # what may change on resume: how long to train, where, and how often to log
        cfg = TrainConfig(**{**asdict(saved), "epochs": cfg.epochs, "device": cfg.device,
                             "max_steps": cfg.max_steps, "max_minutes": cfg.max_minutes,
                             "log_every": cfg.log_every, "step": cfg.step,
                             "precision": cfg.precision})
        train_ids, val_ids = ckpt["split"]["train"], ckpt["split"]["val"]
    else:
        torch.manual_seed(cfg.seed)
        train_ids, val_ids = split_episodes(dataset, cfg.val_fraction, cfg.seed)
        train_ids = training_share(train_ids, cfg.train_fraction, cfg.seed)
    train_ds = window_dataset(dataset, train_ids, cfg.window)
    val_ds = window_dataset(dataset, val_ids, cfg.window)
    if len(train_ds) == 0:
        raise DloDataError(f"no training window of {cfg.window} transitions; use a smaller "
                           "--window", file=str(dataset))
    if len(val_ds) == 0:
        raise DloDataError(f"the {len(val_ids)} held-out episodes hold no window of "
                           f"{cfg.window} transitions; use a smaller --window", file=str(dataset))
    run.mkdir(parents=True, exist_ok=True)  # only once the dataset has opened and has windows
    (run / CONFIG).write_text(json.dumps({"dataset": str(dataset.resolve()),
                                          "train": asdict(cfg)}, indent=2))
    batches = Batches(train_ds, cfg.batch_size, device, shuffle=True, seed=cfg.seed)
    val_batches = Batches(val_ds, max(cfg.batch_size, 64), device, shuffle=False, seed=0)

    if ckpt is not None:
        model = load_model(ckpt["model"], device)
    else:
        model = ForwardDLO(ForwardDLOConfig.from_dict(cfg.model)).to(device)
        model.set_normalization(normalization_of(train_ds))
    mode = resolve_mode(cfg.step, device)
    opt = make_optimizer(model, cfg.lr, mode)
    st = TrainState()
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        for group in opt.param_groups:  # the saved groups carry the saving run's mode
            group["capturable"] = mode == "graph"
        for state in opt.state.values():  # capturable Adam counts its steps on the device
            if "step" in state:
                state["step"] = state["step"].to(device if mode == "graph" else "cpu")
        st = TrainState(**ckpt["state"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if device.type == "cuda" and ckpt["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"], device)
    log = MetricsLog(run / METRICS)

    def save(path: Path) -> None:
        _atomic_save({
            "model": save_model(model), "optimizer": opt.state_dict(), "state": asdict(st),
            "train_config": asdict(cfg), "split": {"train": train_ids, "val": val_ids},
            "dataset": str(dataset.resolve()), "param_counts": model.param_counts(),
            "rng": {"torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None},
        }, path)

    steps_per_epoch = len(batches)
    t0, base = time.monotonic(), st.elapsed_s
    stop, last, fresh = "epochs", {}, False
    if ckpt is None:
        log.write({"kind": "start", "dataset": str(dataset), "train_windows": len(train_ds),
                   "val_windows": len(val_ds), "params": model.param_counts(),
                   "config": asdict(cfg)})
    if on_start is not None:
        on_start({"train_windows": len(train_ds), "val_windows": len(val_ds),
                  "params": model.param_counts()["total"], "device": str(device),
                  "resumed_at_step": st.step})
    model.train()
    step = TrainStep(model, opt, cfg.grad_clip, mode, cfg.batch_size,
                     cfg.precision)  # type: ignore[arg-type]
    # one bar for the whole run (epochs x batches); the epoch and validation RMSE ride on it
    bar = tqdm(total=cfg.epochs * steps_per_epoch,
               initial=min(st.epoch * steps_per_epoch + st.batch_in_epoch,
                           cfg.epochs * steps_per_epoch),
               disable=not progress, unit="step", dynamic_ncols=True, desc="train")
    while st.epoch < cfg.epochs and stop == "epochs":
        fresh = False
        bar.set_description(f"epoch {st.epoch + 1}/{cfg.epochs}")
        for b in batches.epoch(st.epoch, skip=st.batch_in_epoch):
            frac = st.epoch + st.batch_in_epoch / steps_per_epoch
            beta = min(1.0, frac / cfg.beta_epochs) if cfg.beta_epochs > 0 else 1.0
            parts = step(b, beta)
            st.step += 1
            st.batch_in_epoch += 1
            st.elapsed_s = base + time.monotonic() - t0
            bar.update(1)
            if st.step % cfg.log_every == 0:
                vals = {k: float(v) for k, v in parts.items()}
                bar.set_postfix(loss=f"{vals['loss']:.3g}", beta=f"{beta:.2f}")
                log.write({"kind": "train", "epoch": st.epoch, "step": st.step, "beta": beta,
                           **vals, "elapsed_s": round(st.elapsed_s, 2)})
            if cfg.max_steps is not None and st.step >= cfg.max_steps:
                stop = "max_steps"
            elif cfg.max_minutes is not None and time.monotonic() - t0 >= 60 * cfg.max_minutes:
                stop = "max_minutes"
            if stop != "epochs":
                break
        if st.batch_in_epoch >= steps_per_epoch:
            st.epoch += 1
            st.batch_in_epoch = 0
        if stop == "epochs" or st.batch_in_epoch == 0:
            last = {"kind": "epoch", "epoch": st.epoch, "step": st.step,
                    **one_step_rmse(model, val_batches), "elapsed_s": round(st.elapsed_s, 2)}
            log.write(last)
            fresh = True
            bar.set_postfix(val_mm=f"{last['val_rmse_mm']:.3f}",
                            hold_mm=f"{last['val_zoh_mm']:.3f}")
            if on_epoch is not None:
                on_epoch(last)
            if last["val_rmse_mm"] < st.best_val_mm:
                st.best_val_mm = last["val_rmse_mm"]
                save(run / BEST)
        save(run / LAST)
    bar.close()
    if not fresh:  # stopped mid-epoch (or nothing left to do): report where validation stands
        last = {"kind": "stop", "epoch": st.epoch, "step": st.step,
                **one_step_rmse(model, val_batches), "elapsed_s": round(st.elapsed_s, 2)}
        log.write(last)
        if last["val_rmse_mm"] < st.best_val_mm:
            st.best_val_mm = last["val_rmse_mm"]
            save(run / BEST)
            save(run / LAST)
    return {**last, "stop": stop, "run": str(run)}
