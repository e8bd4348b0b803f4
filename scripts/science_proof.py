#!/usr/bin/env python3
"""Does our data teach ForwardDLO what the paper reports? One resumable command on one GPU.

    python scripts/science_proof.py --work out/science --device cuda:0

runs, printing each `dlo-data` command before it runs it (the sequence a user can also type):

1. generate  `dlo-data generate --recipe forwarddlo --episodes N` (resumed; stopped with SIGINT at
             --gen-minutes, which commits every finished episode: the rest use what is committed);
2. release   `dlo-data release` of it: the release's split rule holds out the test episodes
             (--test-share, at least 200 episodes where the data allows);
3. train     `dlo-data train --train-fraction F` for each fraction (default 1, 0.1, 0.01: the
             same held-out episodes, nested training subsets), paper settings (batch 32,
             whole-episode windows, Adam 5e-4), each up to its --train-minutes, resumed;
4. eval      `dlo-data eval --episodes test --horizon 50` for each run: open-loop RMSE per step
             with zero-order hold beside it, mean and standard error;
5. report    the data-scaling table and figure (RMSE at t = 1, 10, 50 against training
             transitions, the paper's 22.3 mm at t = 50 drawn on it), trainer throughput and the
             projected wall time of the paper's regime: WORK/report/scaling.{md,png,json}.

Every stage resumes, so the sequence can run over several short GPU sessions. What the figures
depend on: the number of generated episodes (data size), the minutes of training per run (the
paper trains 200 epochs over 2.42 M transitions), the card, and the recipe (forwarddlo).
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CLI = [sys.executable, "-m", "dlo_data.cli"]


def sh(args: list[str], *, minutes: float | None = None, ok: tuple[int, ...] = (0,)) -> int:
    """Run one dlo-data command, printed first; SIGINT at `minutes` (it then commits/saves)."""
    print("$ dlo-data " + " ".join(shlex.quote(a) for a in args[len(CLI):]), flush=True)
    proc = subprocess.Popen(args)
    try:
        proc.wait(timeout=None if minutes is None else minutes * 60)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:  # committed episodes survive a kill (30 s commits)
            print("the command did not stop within 20 s of SIGINT: killed; what it committed "
                  "is kept", flush=True)
            proc.kill()
            proc.wait()
            return proc.returncode
    if proc.returncode not in ok + (130, -signal.SIGINT):
        raise SystemExit(f"error: command failed with exit {proc.returncode}")
    return proc.returncode


def manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def generate(a: argparse.Namespace, data: Path) -> None:
    args = CLI + ["generate", "--recipe", a.recipe, "--out", str(data), "--episodes",
                  str(a.episodes), "--device", a.device, "--commit-every", "30",
                  "--solver-path", a.solver_path]
    if a.worlds:
        args += ["--worlds", str(a.worlds)]
    if (data / "manifest.json").exists():
        args.append("--resume")
    sh(args, minutes=a.gen_minutes)


def release(a: argparse.Namespace, data: Path, rel: Path) -> None:
    n = len(manifest(data)["episodes"]["id"])
    if (rel / "manifest.json").exists():
        if manifest(rel)["totals"]["episodes"] == n:
            return
        print(f"the dataset grew to {n} episodes: rebuilding the release", flush=True)
    if n < 20:
        raise SystemExit(f"error: only {n} episodes committed in {data}; generate more first")
    share = min(0.5, max(a.test_share, 200 / n))
    sh(CLI + ["release", str(data), "--out", str(rel), "--test-share", f"{share:.4f}",
              "--no-mcap", "--no-figures", "--overwrite", "--name", "science-proof"])


def train_transitions(run: Path, rel: Path) -> int:
    import torch

    ckpt = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    m = manifest(rel)["episodes"]
    rows = dict(zip(m["id"], m["rows"]))
    return int(sum(rows[e] - 1 for e in ckpt["split"]["train"]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=REPO / "out" / "science")
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--recipe", default="forwarddlo")
    p.add_argument("--episodes", type=int, default=2000, help="episodes to generate")
    p.add_argument("--worlds", type=int, default=2048)
    p.add_argument("--solver-path", default="newton", choices=("newton", "fused"))
    p.add_argument("--gen-minutes", type=float, default=8.0)
    p.add_argument("--test-share", type=float, default=0.10)
    p.add_argument("--fractions", default="1,0.1,0.01")
    p.add_argument("--train-minutes", default="6,2,1", help="per fraction, same order")
    p.add_argument("--stages", default="generate,release,train,eval,report")
    p.add_argument("--results", type=Path, help="copy the report files here too")
    a = p.parse_args()
    fractions = [float(x) for x in a.fractions.split(",")]
    minutes = [float(x) for x in a.train_minutes.split(",")]
    if len(minutes) != len(fractions):
        p.error("--train-minutes needs one value per --fractions entry")
    stages = set(a.stages.split(","))
    work = a.work
    data, rel, report = work / "data", work / "release", work / "report"
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    if "generate" in stages:
        generate(a, data)
    if "release" in stages:
        release(a, data, rel)
    runs = {f: work / f"run-{f:g}" for f in fractions}
    if "train" in stages:
        for f, m in zip(fractions, minutes):
            run = runs[f]
            args = CLI + ["train", str(rel), "--out", str(run), "--device", a.device,
                          "--train-fraction", f"{f:g}", "--max-minutes", f"{m:g}", "--epochs",
                          "200", "--quiet"]
            if (run / "last.pt").exists():
                args.append("--resume")
            sh(args)
    if "eval" in stages:
        for f in fractions:
            sh(CLI + ["eval", str(runs[f]), str(rel), "--episodes", "test", "--horizon", "50",
                      "--device", a.device, "--out", str(work / f"eval-{f:g}")])
    if "report" in stages:
        from dlo_data.models import scaling

        pts = [scaling.point(runs[f], work / f"eval-{f:g}" / "rmse.json",
                             train_transitions(runs[f], rel))
               for f in fractions if (work / f"eval-{f:g}" / "rmse.json").exists()]
        if not pts:
            raise SystemExit("error: no evaluated run yet; run the train and eval stages")
        paths = scaling.write(pts, report, title=f"{a.recipe}: data scaling")
        print(paths["md"].read_text(), flush=True)
        if a.results:
            a.results.mkdir(parents=True, exist_ok=True)
            for path in paths.values():
                (a.results / path.name).write_bytes(path.read_bytes())
    print(f"science_proof: done in {(time.monotonic() - t0) / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
