"""Run one benchmark on this tree and on another git ref, side by side, in one run.

A "within x % of main" figure measured on a shared machine means little unless both trees run
the same benchmark code, with the same arguments, interleaved in time: here the benchmark
script of *this* tree runs `--rounds` times per tree as a child process (its `--measure-json`
mode), alternately (this, ref; ref, this; ...), with `PYTHONPATH` naming the tree whose
`dlo_data` it imports. The figure is the median over rounds of the paired ratio (this / ref of
the times; the pairs ran next to each other, so load changes hit both). The ref is exported
with `git archive` into /tmp/dlo-bench-trees/<commit> (no worktree registered, nothing of
this checkout changed); a folder may be named instead of a ref.

Each child prints one JSON object as its last line: metric -> value, where a name ending in
`_s` is seconds (lower is better) and any other a rate (higher is better).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
THIS_TREE = HERE.parent
TREES = Path(tempfile.gettempdir()) / "dlo-bench-trees"
LIMIT = 0.05  # the "within 5 %"


def _bad_argument(message: str) -> None:
    """Bad input: one line naming the argument, exit 2."""
    print(message, file=sys.stderr)
    raise SystemExit(2)


def tree_of(ref: str) -> tuple[Path, str]:
    """(folder holding a `dlo_data` package, its name for the report) for a ref or a folder."""
    p = Path(ref)
    if p.is_dir():
        if not (p / "dlo_data").is_dir():
            _bad_argument(f"--against {ref}: no dlo_data/ in that folder")
        return p.resolve(), str(p.resolve())
    done = subprocess.run(["git", "-C", str(THIS_TREE), "rev-parse", "--verify", "-q",
                           f"{ref}^{{commit}}"], capture_output=True, text=True)
    if done.returncode != 0:
        _bad_argument(f"--against {ref}: neither a folder nor a commit of {THIS_TREE}")
    sha = done.stdout.strip()
    out = TREES / sha
    if not (out / ".complete").exists():
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile() as tar:
            subprocess.run(["git", "-C", str(THIS_TREE), "archive", sha], stdout=tar, check=True)
            tar.seek(0)
            with tarfile.open(fileobj=tar) as t:
                safe = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
                t.extractall(out, **safe)
        (out / ".complete").touch()
    return out, f"{ref} ({sha[:10]})"


def _child(script: Path, tree: Path, argv: list[str], work: Path) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, str(script), *argv, "--measure-json", str(work)],
                          env=env, capture_output=True, text=True)
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        sys.exit(f"{script.name} on {tree} failed (exit {done.returncode}):\n"
                 f"{done.stdout[-2000:]}{done.stderr[-4000:]}")
    out: dict[str, float] = json.loads(lines[-1])
    imported = out.pop("dlo_data_from", None)
    if imported is not None and not str(imported).startswith(str(tree)):
        sys.exit(f"the child meant for {tree} imported dlo_data from {imported}")
    return out


def imported_from() -> str:
    """Where the child's `dlo_data` came from (the parent checks it is the tree it meant)."""
    import dlo_data

    return str(Path(dlo_data.__file__).resolve().parent)


def compare(script: Path, ref: str, argv: list[str], rounds: int, work: Path) -> int:
    """Run `script` `rounds` times on this tree and on `ref`, alternating; print the paired
    ratios. Returns 1 when a metric is over `LIMIT` by both the paired median and the ratio of
    the medians, else 0."""
    if rounds < 1:
        _bad_argument(f"--rounds {rounds}: at least 1 round")
    tree, name = tree_of(ref)
    print(f"side by side: this tree {THIS_TREE} vs {name}; {rounds} rounds, alternating; "
          f"args {' '.join(argv) or '(defaults)'}; load average at the start {os.getloadavg()}; "
          f"{os.cpu_count()} CPUs", flush=True)
    runs: dict[str, list[dict[str, float]]] = {"this": [], "ref": []}
    for r in range(rounds):
        order = [("this", THIS_TREE), ("ref", tree)]
        for label, t in order if r % 2 == 0 else order[::-1]:
            runs[label].append(_child(script, t, argv, work / label))
        print(f"  round {r + 1}/{rounds} done, load {os.getloadavg()[0]:.1f}", flush=True)
    keys = [k for k in runs["this"][0] if k in runs["ref"][0]]
    print(f"\n{'metric':32s}{'ref median':>11s}{'this median':>12s}{'paired':>8s}{'min..max':>12s}"
          f"{'of medians':>11s}   (this/ref of the time: > 1 is slower)")
    over = []
    for k in keys:
        a = [run[k] for run in runs["this"]]
        b = [run[k] for run in runs["ref"]]
        ratios = [(x / y if k.endswith("_s") else y / x) for x, y in zip(a, b)]
        med, ma, mb = statistics.median(ratios), statistics.median(a), statistics.median(b)
        of_medians = ma / mb if k.endswith("_s") else mb / ma
        if min(med, of_medians) > 1 + LIMIT:
            over.append(k)
        print(f"{k:32s}{mb:11.4g}{ma:12.4g}{med:8.3f}{f'{min(ratios):.2f}..{max(ratios):.2f}':>12s}"
              f"{of_medians:11.3f}{'  OVER 5 %' if max(med, of_medians) > 1 + LIMIT else ''}")
    print("paired = median over rounds of this/ref of one pair (run next to each other); "
          "of medians = this tree's median / the ref's. The spread (min..max) is the noise of "
          "this machine: a ratio inside it is not a measured difference.")
    print(f"over 5 % by both estimators: {', '.join(over) if over else 'none'}")
    print(f"load average at the end {os.getloadavg()}")
    return 1 if over else 0
