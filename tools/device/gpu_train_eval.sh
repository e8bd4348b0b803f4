#!/usr/bin/env bash
# ForwardDLO on one GPU, end to end: generate (or reuse) a Newton dataset, train for a fixed
# time, evaluate open loop at horizon 50, time planning throughput, print a short table.
#
#   tools/device/gpu_train_eval.sh [all|generate|train|eval]       (default: all)
#
# Every stage fits one 10-minute device call, and a stage run again continues its work
# (generation and training resume), so on a warm machine run: generate, train, eval. State lives
# under $WORK (default out/gpu, ignored by git, hence kept between calls on the same machine).
#
# Knobs (environment): DATA (an existing dataset: skip generation), RECIPE (forwarddlo),
# EPISODES (4096), WORLDS (1024 episodes simulated at once; a batch must finish inside
# GEN_MINUTES to be committed), GEN_MINUTES (8, includes Warp's kernel compile on a bare machine),
# TRAIN_MINUTES (8), EPOCHS (200), BATCH (32), WINDOW (0 = whole episodes), DEVICE (cuda),
# PLAN_ARGS (extra benchmarks/planning.py flags), RESULTS (copy the reports there, e.g. $OUT).
# Needs torch, numpy, pyarrow, typer, tqdm, matplotlib; generation also warp-lang 1.19, newton
# 1.8, mcap and zstandard.
set -euo pipefail
cd "$(dirname "$0")/../.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
STAGE=${1:-all}
WORK=${WORK:-out/gpu}
DATA_GIVEN=${DATA:+1}
DATA=${DATA:-$WORK/data}
RUN=${RUN:-$WORK/run}
DEVICE=${DEVICE:-cuda}
CLI=(python -m dlo_data.cli)
mkdir -p "$WORK"

generate() {
  if [[ -n "$DATA_GIVEN" ]]; then echo "using the given dataset $DATA"; return 0; fi
  local resume=()
  [[ -f "$DATA/manifest.json" ]] && resume=(--resume)
  local rc=0 gen_dev=$DEVICE
  [[ $gen_dev == cuda ]] && gen_dev=cuda:0
  # SIGINT at the deadline: generate commits every finished episode and exits 130
  timeout -s INT -k 60 "${GEN_MINUTES:-8}m" "${CLI[@]}" generate --recipe "${RECIPE:-forwarddlo}" \
    --out "$DATA" --episodes "${EPISODES:-4096}" --worlds "${WORLDS:-1024}" \
    --device "$gen_dev" --commit-every 30 "${resume[@]}" || rc=$?
  [[ $rc -eq 0 || $rc -eq 124 || $rc -eq 130 ]] || exit $rc
  "${CLI[@]}" info "$DATA"
}

train() {
  local resume=()
  [[ -f "$RUN/last.pt" ]] && resume=(--resume)
  "${CLI[@]}" train "$DATA" --out "$RUN" --device "$DEVICE" --epochs "${EPOCHS:-200}" \
    --batch-size "${BATCH:-32}" --window "${WINDOW:-0}" --max-minutes "${TRAIN_MINUTES:-8}" \
    --quiet "${resume[@]}"
}

evaluate() {
  "${CLI[@]}" eval "$RUN" "$DATA" --horizon 50 --device "$DEVICE" --out "$WORK/eval"
  # the repo's own acceptance check on this generated set: 400 steps beat the hold
  DLO_DATA_NEWTON_DATASET="$DATA" DLO_DATA_NEWTON_DEVICE="$DEVICE" \
    python -m pytest -q -s -p no:cacheprovider tests/test_models_newton.py || echo "newton test FAILED"
  python benchmarks/planning.py --run "$RUN" --dataset "$DATA" --device "$DEVICE" \
    --device cpu --tf32 --json "$WORK/planning.json" ${PLAN_ARGS:-}
  python - "$WORK" "$RUN" "$DATA" <<'PY'
import json, sys
from pathlib import Path
work, run, data = map(Path, sys.argv[1:])
ev = json.loads((work / "eval" / "rmse.json").read_text())
plan = json.loads((work / "planning.json").read_text())
man = json.loads((data / "manifest.json").read_text())
rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
last = [r for r in rows if r["kind"] in ("epoch", "stop")][-1]
eps = len(man["episodes"]["id"]); tr = sum(man["episodes"]["rows"]) - eps
print(f"\n== ForwardDLO on {data}: {eps} episodes, {tr} transitions")
print(f"trained {last['step']} steps ({last['epoch']} epochs, {last['elapsed_s'] / 60:.1f} min); "
      f"one-step val RMSE {last['val_rmse_mm']:.2f} mm vs hold {last['val_zoh_mm']:.2f} mm")
print(f"open loop, {ev['episodes']} {ev['scope']}:")
print(f"{'t':>4} {'model mm':>9} {'hold mm':>9}")
for t in (1, 10, 50):
    if t <= len(ev["steps"]):
        print(f"{t:>4} {ev['model_mm'][t - 1]:>9.2f} {ev['zoh_mm'][t - 1]:>9.2f}")
print("planning throughput, candidates per 1/30 s control period:")
for p in plan:
    print(f"  {p['device']}{' TF32' if p.get('tf32') else ''}: {p['candidates_per_period']:,.0f} "
          f"({p['mean_ms']:.2f} ms per call of {p['batch']}, {p['repetitions']} reps)")
PY
}

case "$STAGE" in
  generate) generate ;;
  train) train ;;
  eval) evaluate ;;
  all) generate; train; evaluate ;;
  *) echo "usage: $0 [all|generate|train|eval]" >&2; exit 2 ;;
esac
if [[ -n "${RESULTS:-}" ]]; then
  mkdir -p "$RESULTS"
  cp "$RUN/metrics.jsonl" "$RESULTS/" 2>/dev/null || true
  cp "$WORK/eval/rmse.csv" "$WORK/eval/rmse.png" "$WORK/eval/rmse.json" "$RESULTS/" \
    2>/dev/null || true
  cp "$WORK/planning.json" "$RESULTS/" 2>/dev/null || true
fi
