#!/usr/bin/env python3
"""Device plumbing (not a user tool): from a `benchmarks/generate.py --max-registers-variants`
run, the kernel variant and the generation settings for `scripts/science_proof.py` on this card.

Why: a lease is ~30 minutes and generation is most of it. The science run wants >= 300 k
transitions: 3 x W episodes of 56 transitions. The "waves" are a sizing rule only: on an H100
(2026-12-22) episode lengths spread so widely that worlds finish continuously, and the run ends
with a drain of about one episode length (`docs/generate.md`), which the minutes here do not
include. This picks the fastest variant (kept only when it beats the
first, Newton's own kernels, by >= 3 %), then the largest W <= 2048 whose three waves fit in
--gen-max minutes at that variant's measured rate (less the command's ~10 % overhead), and the
--max-minutes budget for them with a margin (the episode count bounds the work; the budget only
has to let the third wave start). Prints shell assignments to `eval`.

    eval "$(python tools/device/pick_generation.py variants.json --gen-max 18)"
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
from pathlib import Path

TRANSITIONS = 56  # forwarddlo episodes
WAVES = 3
COMMAND_SHARE = 0.88  # the command's rate over the benchmark's (measured 0.86 on an H100)
MARGIN_MIN = 0.8  # world build, the first frames, the spread of the last wave's episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("json", type=Path)
    ap.add_argument("--gen-max", type=float, default=18.0, help="most generation minutes")
    ap.add_argument("--target", type=int, default=300_000, help="transitions wanted")
    a = ap.parse_args()
    rows = [r for r in json.loads(a.json.read_text())
            if r.get("ms_per_substep") and r.get("tr_per_s_est")]
    if not rows:
        raise SystemExit("pick_generation: no measured variant in " + str(a.json))
    base, best = rows[0], min(rows, key=lambda r: r["ms_per_substep"] / r["W"])
    if best["ms_per_substep"] / best["W"] > 0.97 * base["ms_per_substep"] / base["W"]:
        best = base
    variant = best.get("variant", "none")
    rope = any(p.strip().lower() == "rope" for p in variant.split("+"))
    caps = ",".join(p for p in variant.split("+") if "=" in p)
    # substeps per transition from the benchmark's own estimate: tr/s = W / (spt x s/substep)
    spt = best["W"] / (best["tr_per_s_est"] * best["ms_per_substep"] / 1e3)
    us_world = best["ms_per_substep"] * 1e3 / best["W"]  # per world-substep, ~flat in W
    per_world_s = WAVES * TRANSITIONS * spt * us_world * 1e-6 / COMMAND_SHARE  # 3 waves, 1 world
    worlds = min(2048, math.ceil(a.target / (WAVES * TRANSITIONS) / 64) * 64)
    fit = int((a.gen_max - MARGIN_MIN) * 60 / per_world_s) // 64 * 64
    worlds = max(256, min(worlds, fit))
    gen_min = worlds * per_world_s / 60 + MARGIN_MIN
    # the episodes (3 waves) bound the work; --max-minutes only has to let the third wave start
    # when the command runs slower than assumed (else: a cliff to two waves)
    budget = gen_min * 1.12
    out = {
        "DLO_DATA_ROPE_KERNELS": "1" if rope else "",
        "DLO_DATA_CUDA_MAX_REGISTERS": caps,
        "WORLDS": str(worlds),
        "EPISODES": str(WAVES * worlds),
        "GEN_MIN": f"{budget:.1f}",
        "PICKED": f"{variant} ({best['ms_per_substep']:.2f} ms/substep at W={best['W']}, "
                  f"{spt:.0f} substeps/transition): W={worlds}, {WAVES * worlds * TRANSITIONS:,}"
                  f" transitions in ~{gen_min:.1f} min",
    }
    for k, v in out.items():
        print(f"export {k}={shlex.quote(v)}")


if __name__ == "__main__":
    main()
