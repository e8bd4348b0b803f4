"""Throughput of `dlo-data generate`: transitions/s against the number of worlds W.

Prints, per W: model build time, kernel compile + graph capture time, substeps per transition,
frame rate, transitions/s (measured over the steady part of the run, and estimated from the frame
rate when too few transitions finish in the time budget, as on CPU), and GPU memory in use.
The goal is the full forwarddlo recipe (2,419,200 transitions) in <= 30 min on one
H100, i.e. >= 1,350 transitions/s.

    python benchmarks/generate.py --device cpu                # W = 1, 8, 64, ~1 min each
    python benchmarks/generate.py --device cuda:0             # W = 64, 512, 2048, 8192
    python benchmarks/generate.py --device cuda:0 --worlds 2048 --json generate-h100-DATE.json

`--json FILE` writes one object per W (card, date, commit, W, path, ms_per_substep, tr_per_s
measured, tr_per_s_est, max_registers and the rest of the row), rewritten after each W so a run
cut short keeps what it measured.

Register-cap variants side by side (dlo_data/sim/kernel_tuning.py): each variant runs in a fresh
subprocess with `DLO_DATA_CUDA_MAX_REGISTERS` set to it, so Warp compiles that variant's kernels
(once; they are cached after), and the table compares ms/substep and tr/s against the first:

    python benchmarks/generate.py --device cuda:0 --worlds 2048 --seconds 40 \
        --max-registers-variants "none;accumulate_body_body_contacts_per_body=128"

A variant may also be `rope` (sets `DLO_DATA_ROPE_KERNELS=1`: the ROD-only body solve and joint
duals of dlo_data/sim/rod_kernels.py) or `rope+CAPS`, e.g.
`"none;rope;rope+accumulate_body_body_contacts_per_body=128;accumulate_body_body_contacts_per_body=128"`.
Every other variant runs with `DLO_DATA_ROPE_KERNELS` unset, whatever the caller's environment.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NoReturn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _provenance import stamp  # noqa: E402 - benchmarks/ is on sys.path

os.environ.setdefault("WARP_CACHE_PATH", str(Path.home() / ".cache" / "dlo-data-warp"))

GOAL = 1350.0
CAPS_ENV = "DLO_DATA_CUDA_MAX_REGISTERS"  # dlo_data.sim.kernel_tuning.ENV, without importing it
ROPE_ENV = "DLO_DATA_ROPE_KERNELS"  # dlo_data.sim.rod_kernels.ENV


def bench(recipe, worlds: int, device: str, seconds: float, poll: int, fpt_hint: float | None):
    import numpy as np
    import warp as wp

    from dlo_data.sim.batch import BatchRunner
    from dlo_data.sim.driver import run_episodes

    t0 = time.perf_counter()
    runner = BatchRunner(recipe, worlds, device)
    setup = time.perf_counter() - t0
    dev = wp.get_device(device)
    mem = (dev.total_memory - dev.free_memory) / 2**30 if dev.is_cuda else float("nan")
    T = recipe.transitions
    records: list = []
    samples: list[tuple[float, int, int]] = []  # (time, completed transitions, frames)
    start = time.perf_counter()

    def on_frames(_n: int) -> None:
        wp.synchronize_device(dev)
        done = T * len(records) + int(runner.steps().sum())
        samples.append((time.perf_counter() - start, done, runner.timing.frames))

    def stop() -> bool:
        return time.perf_counter() - start > seconds

    for rec in run_episodes(recipe, 0, itertools.count(), runner, poll_frames=poll,
                            on_frames=on_frames, stop=stop):
        records.append(rec)
    wall = time.perf_counter() - start
    settle = [float(s) for r in records for s in r.diagnostics["settle_time"]]
    sf = runner.settle_frames.numpy()
    steps = runner.steps()
    for w in range(worlds):  # transitions finished by episodes still running
        settle += [float(x) * recipe.solver.frame_dt for x in sf[w, : steps[w]]]
    fpt = recipe.manip_frames + (np.mean(settle) / recipe.solver.frame_dt if settle else np.nan)
    if not np.isfinite(fpt) and fpt_hint:
        fpt = fpt_hint
    fps = runner.timing.frames / wall
    est = worlds * fps / fpt if np.isfinite(fpt) else float("nan")
    measured = float("nan")
    n_done = samples[-1][1] if samples else 0
    if len(samples) > 2 and n_done >= 2 * worlds:
        # steady state: from the first time every world has finished one transition
        i0 = next((i for i, s in enumerate(samples) if s[1] >= worlds), 0)
        (ta, ca, _), (tb, cb, _) = samples[i0], samples[-1]
        if tb > ta:
            measured = (cb - ca) / (tb - ta)
    return {
        "W": worlds,
        "build_s": runner.world.build_seconds,
        "compile_s": runner.timing.compile_seconds + runner.timing.capture_seconds,
        "setup_s": setup,
        "substeps_per_tr": fpt * recipe.solver.substeps,
        "frames_per_s": fps,
        "ms_per_substep": 1000.0 / (fps * recipe.solver.substeps),
        "tr_done": n_done,
        "tr_per_s": measured,
        "tr_per_s_est": est,
        "gpu_mem_gib": mem,
        "graph": runner.graph is not None,
        "fpt": fpt,
    }


def json_rows(rows: list[dict], recipe, device: str) -> list[dict]:  # noqa: ANN001
    """The rows as JSON objects: NaN (nothing measured) becomes null."""
    meta = {**stamp(device), "device": device, "recipe": recipe.name, "path": recipe.solver.path,
            "max_registers": os.environ.get(CAPS_ENV, "").strip() or "none",
            "rope_kernels": _rope_on()}
    return [{**meta, **{k: (None if isinstance(v, float) and math.isnan(v) else v)
                        for k, v in r.items()}} for r in rows]


def _fail(message: str) -> NoReturn:
    """Bad input: one line on stderr, exit 2."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def _rope_on() -> bool:
    return os.environ.get(ROPE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def split_variant(variant: str) -> tuple[bool, str]:
    """`"rope+name=N,name=N"` -> (rope kernels on, the caps text); `"none"` -> (False, "")."""
    rope, caps = False, []
    for part in (p.strip() for p in variant.split("+")):
        if not part:
            _fail(f"--max-registers-variants: empty part in {variant!r} (e.g. 'rope+NAME=N')")
        if part.lower() == "rope":
            if rope:
                _fail(f"--max-registers-variants: 'rope' is given twice in {variant!r}")
            rope = True
        elif part.lower() != "none":
            caps.append(part)
    return rope, ",".join(caps)


def parse_variants(text: str) -> list[str]:
    """`"none;name=N,name=N;..."` -> the variants, each checked (syntax and kernel names) before
    any of them runs, so a typo in the last one does not cost the first ones' GPU time."""
    from dlo_data.sim.kernel_tuning import KernelTuningError, check_names, parse_caps

    variants = [v.strip() for v in text.split(";") if v.strip()]
    if not variants:
        _fail("--max-registers-variants: no variant given (e.g. 'none;solve_rigid_body=168')")
    try:
        names = set()
        for v in variants:
            names |= set(parse_caps(split_variant(v)[1], source="--max-registers-variants"))
        if names:
            check_names(names, source="--max-registers-variants")
    except KernelTuningError as exc:
        _fail(str(exc))
    if len({split_variant(v) for v in variants}) != len(variants):
        _fail(f"--max-registers-variants: a variant is given twice in {text!r}")
    return variants


def run_variants(a: argparse.Namespace, variants: list[str]) -> None:
    """Each variant in a fresh interpreter (Warp compiles a module once per process, so only a
    new process sees a new cap), then one table with the ratio against the first variant."""
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="dlo-generate-variants-") as tmp:
        for i, variant in enumerate(variants):
            out = Path(tmp) / f"variant{i}.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--device", a.device,
                   "--recipe", a.recipe, "--json", str(out)]
            if a.worlds:
                cmd += ["--worlds", *map(str, a.worlds)]
            if a.seconds is not None:
                cmd += ["--seconds", str(a.seconds)]
            if a.poll is not None:
                cmd += ["--poll", str(a.poll)]
            for item in a.set:
                cmd += ["--set", item]
            rope, caps = split_variant(variant)
            env = {**os.environ, CAPS_ENV: caps, ROPE_ENV: "1" if rope else ""}
            print(f"\n=== variant {i + 1}/{len(variants)}: {variant}", flush=True)
            t0 = time.perf_counter()
            rc = subprocess.run(cmd, env=env).returncode
            wall = time.perf_counter() - t0
            got = json.loads(out.read_text()) if out.exists() else []
            for r in got:
                r["variant"] = variant
                r["process_s"] = round(wall, 1)
            rows += got
            if rc != 0:
                print(f"variant {variant!r} exited {rc} after {wall:.0f} s", file=sys.stderr)
            if a.json:
                a.json.write_text(json.dumps(rows, indent=2))
    first = {r["W"]: r for r in rows if r["variant"] == variants[0]}

    def num(x: float | None) -> float:
        return float("nan") if x is None else float(x)

    print()
    for i, v in enumerate(variants):
        print(f"v{i + 1}: {v}")
    print(f"\n{'variant':>7} {'W':>6} {'compile s':>9} {'ms/substep':>10} {'tr/s meas':>9} "
          f"{'tr/s est':>9} {'speed-up':>8}")
    for r in rows:
        base = first.get(r["W"])
        ratio = num(base["ms_per_substep"]) / num(r["ms_per_substep"]) if base else float("nan")
        print(f"{'v' + str(variants.index(r['variant']) + 1):>7} {r['W']:>6} "
              f"{num(r['compile_s']):>9.1f} "
              f"{num(r['ms_per_substep']):>10.2f} {num(r['tr_per_s']):>9.1f} "
              f"{num(r['tr_per_s_est']):>9.1f} {ratio:>7.3f}x")
    print("speed-up: v1's ms/substep over this variant's, same W; compile s: kernel compile "
          "(a new cap is compiled once, then cached) and graph capture")
    missing = [v for v in variants if not any(r["variant"] == v for r in rows)]
    if missing:
        sys.exit(f"no figures from: {', '.join(missing)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--worlds", type=int, nargs="*")
    ap.add_argument("--seconds", type=float, default=None, help="wall budget per W")
    ap.add_argument("--recipe", default="forwarddlo")
    ap.add_argument("--poll", type=int, default=None, help="frames between host polls")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a recipe value, e.g. --set solver.broad_phase=sap")
    ap.add_argument("--json", type=Path, metavar="FILE",
                    help="write the measured rows here (card, date, commit, W, path, ...)")
    ap.add_argument("--max-registers-variants", metavar="'none;NAME=N,...;rope;rope+NAME=N'",
                    help="run each variant in a fresh process and compare them: register caps "
                         "(DLO_DATA_CUDA_MAX_REGISTERS), 'rope' (DLO_DATA_ROPE_KERNELS=1) or both "
                         "joined by '+'")
    a = ap.parse_args()
    from dlo_data.sim.generate import warp_setup

    warp_setup()  # our kernel cache, no banner
    from dlo_data.errors import RecipeError
    from dlo_data.sim.kernel_tuning import KernelTuningError, parse_caps
    from dlo_data.sim.recipe import load_recipe, with_overrides

    try:
        recipe = with_overrides(load_recipe(a.recipe), a.set)
    except RecipeError as exc:
        _fail(str(exc))
    if a.max_registers_variants is not None:
        run_variants(a, parse_variants(a.max_registers_variants))
        return
    try:
        parse_caps(os.environ.get(CAPS_ENV))
    except KernelTuningError as exc:
        _fail(str(exc))
    cuda = a.device.startswith("cuda")
    worlds = a.worlds or ([64, 512, 2048, 8192] if cuda else [1, 8, 64])
    seconds = a.seconds or (60.0 if cuda else 45.0)
    poll = a.poll or (20 if cuda else 1)
    print(f"overrides: {a.set or 'none'}; register caps: "
          f"{os.environ.get(CAPS_ENV, '').strip() or 'none'}; rope kernels "
          f"{'on' if _rope_on() else 'off'}; solver {recipe.solver}")
    print(f"recipe {recipe.name}: {recipe.solver.substeps} substeps x {recipe.solver.iterations} "
          f"iterations per 1/{recipe.solver.fps:g} s frame, {recipe.manip_frames} manipulation "
          f"frames; device {a.device}; {seconds:g} s per W", flush=True)
    rows, hint = [], None
    for w in worlds:
        try:
            r = bench(recipe, w, a.device, seconds, poll, hint)
        except KernelTuningError as exc:  # a name this Newton does not have
            _fail(str(exc))
        if r["fpt"] == r["fpt"]:
            hint = r["fpt"]
        rows.append(r)
        print(f"  W={w}: {r}", flush=True)
        if a.json:
            a.json.write_text(json.dumps(json_rows(rows, recipe, a.device), indent=2))
    head = (f"{'W':>6} {'build s':>8} {'compile s':>9} {'substeps/tr':>11} {'ms/substep':>10} "
            f"{'tr done':>8} {'tr/s meas':>9} {'tr/s est':>9} {'GPU GiB':>8}")
    print("\n" + head)
    for r in rows:
        print(f"{r['W']:>6} {r['build_s']:>8.1f} {r['compile_s']:>9.1f} "
              f"{r['substeps_per_tr']:>11.0f} {r['ms_per_substep']:>10.2f} {r['tr_done']:>8d} "
              f"{r['tr_per_s']:>9.1f} {r['tr_per_s_est']:>9.1f} {r['gpu_mem_gib']:>8.2f}")
    best = max((r["tr_per_s"] if r["tr_per_s"] == r["tr_per_s"] else r["tr_per_s_est"])
               for r in rows)
    total = recipe.episodes * recipe.transitions
    print(f"\nbest {best:.1f} transitions/s -> full {recipe.name} ({total:,} transitions) in "
          f"{total / best / 3600:.2f} h; goal {GOAL:g}/s (30 min)")


if __name__ == "__main__":
    main()
