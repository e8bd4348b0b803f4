"""`dlo-data train` and `dlo-data eval`: the reference ForwardDLO consumer of a dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

Layout = Literal["table2", "loaders"]  # ForwardDLOConfig.layout
Checkpoint = Literal["best", "last"]
EvalEpisodes = Literal["auto", "val", "test", "all"]


def windows_text(train: int, val: int, window: int) -> str:
    """'1,565 train / 200 validation episodes, whole (--window 0)' rather than 'windows of 0'."""
    if window == 0:
        return f"{train:,} train / {val:,} validation episodes, each one whole window (--window 0)"
    return f"{train:,} train / {val:,} validation windows of {window} transitions"


def _check_device(device: str) -> None:
    from dlo_data.sim.generate import check_device_arguments

    check_device_arguments(device, None)


def _threads(n: int | None) -> None:
    if n:
        import torch

        torch.set_num_threads(n)


def train(
    dataset: Path = typer.Argument(..., help="Dataset folder to train on."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoints, metrics.jsonl."),
    epochs: int = typer.Option(200, "--epochs", min=1, help="Epoch budget (paper: 200)."),
    batch_size: int = typer.Option(
        32, "--batch-size", min=1, help="Windows per batch (paper: 32)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N."),
    window: int = typer.Option(
        0, "--window", min=0,
        help="K transitions per training window; 0 = whole episodes (paper)."
    ),
    lr: float = typer.Option(5e-4, "--lr", help="Adam learning rate (paper: 5e-4)."),
    beta_epochs: float = typer.Option(
        5.0, "--beta-epochs", min=0.0, help="KL weight 0 -> 1 over these."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of split, init, batches and sampling."),
    train_fraction: float = typer.Option(
        1.0, "--train-fraction",
        help="Train on this seeded share of the training episodes (nested, same held-out set); "
             "for data-scaling curves."),
    max_steps: int = typer.Option(None, "--max-steps", min=1, help="Stop after this many steps."),
    max_minutes: float = typer.Option(
        None, "--max-minutes", help="Stop after this many minutes of this call."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out."),
    layout: Layout = typer.Option(
        "table2", "--layout", help="Action inputs: table2 (paper counts) or loaders."
    ),
    step: str = typer.Option(
        "auto", "--step", help="How each optimisation step runs: auto (a captured CUDA graph "
        "on CUDA, else eager), eager or graph. Same arithmetic; the graph is ~10x faster."),
    precision: str = typer.Option(
        "tf32", "--precision", help="Matmul precision on CUDA: tf32 (TF32 tensor cores), fp32 "
        "(exact) or bf16 (autocast heads and decoder). No effect on CPU."),
    threads: int = typer.Option(None, "--threads", min=1, help="CPU threads for torch."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train ForwardDLO (paper Sec. IV-B) on K-step windows; resumable, logs metrics.jsonl."""
    from dlo_data.commands.extras import require
    from dlo_data.errors import DloDataError

    if not 0.0 < train_fraction <= 1.0:
        raise DloDataError(f"--train-fraction must be in (0, 1], not {train_fraction}")
    if not lr > 0:
        raise DloDataError(f"--lr must be > 0 (got {lr:g})")
    if max_minutes is not None and not max_minutes > 0:
        raise DloDataError(f"--max-minutes must be > 0 (got {max_minutes:g})")
    _check_device(device)
    require("train", "torch")
    from dlo_data.models.forwarddlo import ForwardDLOConfig
    from dlo_data.models.train import TrainConfig
    from dlo_data.models.train import train as run_training
    from dlo_data.models.train_step import PRECISIONS, STEP_MODES

    if step not in STEP_MODES:
        raise DloDataError(f"--step must be {', '.join(STEP_MODES)}, not {step!r}")
    if precision not in PRECISIONS:
        raise DloDataError(f"--precision must be {', '.join(PRECISIONS)}, not {precision!r}")
    if step == "graph" and not device.startswith("cuda"):
        raise DloDataError(f"--step graph needs a CUDA --device, not {device!r}")
    _threads(threads)
    cfg = TrainConfig(
        epochs=epochs, batch_size=batch_size, lr=lr, window=window, beta_epochs=beta_epochs,
        seed=seed, device=device, max_steps=max_steps, max_minutes=max_minutes,
        train_fraction=train_fraction, step=step, precision=precision,
        model=ForwardDLOConfig(layout=layout).to_dict(),
    )

    def opening(info: dict) -> None:  # one line; per-epoch figures go to the bar and the log
        again = f", resuming at step {info['resumed_at_step']}" if info["resumed_at_step"] else ""
        typer.echo(f"training ForwardDLO on {dataset}: "
                   f"{windows_text(info['train_windows'], info['val_windows'], window)}, "
                   f"{info['params']:,} parameters, batch {batch_size}, up to {epochs} epochs, "
                   f"on {info['device']}{again}; metrics: {Path(out) / 'metrics.jsonl'}")

    r = run_training(dataset, out, cfg, resume=resume, progress=not quiet, on_start=opening)
    typer.echo(f"stopped ({r['stop']}) at epoch {r['epoch']}, step {r['step']}, "
               f"{r['elapsed_s']:.0f} s: one-step validation RMSE {r['val_rmse_mm']:.3f} mm "
               f"(zero-order hold {r['val_zoh_mm']:.3f} mm, {r['val_transitions']} transitions)")
    if r["stop"] == "epochs" and max_minutes and r["elapsed_s"] < 30 * max_minutes:
        # the paper's 200 epochs assume 2.42 M transitions; a small set runs out of them early
        typer.echo(f"note: the {epochs}-epoch budget ran out after {r['step']} steps, in under "
                   f"half of --max-minutes {max_minutes:g}; pass a larger --epochs (with "
                   "--resume to continue this run) to let the time limit decide")
    typer.echo(f"run: {Path(out).resolve()}")
    typer.echo(f"evaluate: dlo-data eval {out} {dataset} --horizon 50")


def evaluate(
    run: Path = typer.Argument(..., help="Run folder written by dlo-data train."),
    dataset: Path = typer.Argument(..., help="Dataset folder to roll out on."),
    horizon: int = typer.Option(50, "--horizon", min=1, help="Open-loop steps (paper: 50)."),
    episodes: EvalEpisodes = typer.Option(
        "auto", "--episodes",
        help="auto (the run's held-out episodes if DATASET is its training set, else all), "
        "val, test (a release's test split) or all.",
    ),
    checkpoint: Checkpoint = typer.Option("best", "--checkpoint", help="Which checkpoint."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N."),
    out: Path = typer.Option(None, "--out", help="Report folder; default RUN/eval/<dataset>."),
    threads: int = typer.Option(None, "--threads", min=1, help="CPU threads for torch."),
) -> None:
    """Open-loop rollouts (paper Sec. V-A): RMSE per step vs zero-order hold, table and plot."""
    from dlo_data.commands.extras import require
    from dlo_data.errors import DloDataError

    _check_device(device)
    require("eval", "torch", "matplotlib")
    from dlo_data.models.evaluate import open_loop, write_report
    from dlo_data.models.forwarddlo import load_model
    from dlo_data.models.train import load_checkpoint

    _threads(threads)
    which = f"{checkpoint}.pt"
    ckpt = load_checkpoint(run, which)
    same = Path(ckpt["dataset"]).resolve() == dataset.resolve()
    if episodes == "val" and not same:
        raise DloDataError("--episodes val needs the run's own training dataset",
                           file=str(dataset))
    ids = ckpt["split"]["val"] if episodes == "val" or (episodes == "auto" and same) else None
    if episodes == "test":
        ids = _test_split(dataset)
        if set(ids) & set(ckpt["split"]["train"]):
            raise DloDataError("the run trained on episodes of this test split",
                               file=str(dataset))
    model = load_model(ckpt["model"], device).eval()  # the checkpoint read above, not again
    res = open_loop(model, dataset, episodes=ids, horizon=horizon, device=device)
    scope = ("test-split episodes" if episodes == "test" else
             "held-out episodes" if ids is not None else "all episodes")
    dest = out or Path(run) / "eval" / dataset.resolve().name
    title = f"{dataset.resolve().name}: {res.episodes} {scope}, horizon {len(res.steps)}"
    paths = write_report(res, dest, title, meta={"run": str(run), "dataset": str(dataset),
                                                 "scope": scope, "checkpoint": which})
    if len(res.steps) < horizon:
        typer.secho(f"note: --horizon {horizon} cut to {len(res.steps)}: the episodes have at "
                    f"most {len(res.steps)} transitions", fg="yellow", err=True)
    typer.echo(f"open-loop RMSE, {res.episodes} {scope} of {dataset}:")
    typer.echo(res.table())
    typer.echo(f"report: {paths['csv']}  plot: {paths['png']}")


def _test_split(dataset: Path) -> list[int]:
    """The episode ids of a release's test split (a plain dataset has none)."""
    from dlo_data.errors import DloDataError
    from dlo_data.torch_data import ColumnStore

    store = ColumnStore(dataset)
    try:
        pos = store.select(split="test")
    except DloDataError as exc:
        raise DloDataError(f"--episodes test needs a release with a test split ({exc.reason})",
                           file=str(dataset)) from exc
    ids = [int(store.episodes.episode_id[p]) for p in pos]
    if not ids:
        raise DloDataError("the test split is empty", file=str(dataset))
    return ids


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.command("eval")(evaluate)
