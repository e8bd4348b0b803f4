#!/usr/bin/env bash
# One GPU lease, time-boxed (about 5 minutes): the Ray GPU-actor generation path, then the
# ForwardDLO reference trainer, open-loop evaluation and planning throughput on CUDA.
# Expects the wheels reassembled under /tmp/wh (see the note in the closing report) and
# CPU_DATA, a dataset generated on CPU, carried in. Prints a short table at the end.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/gpu-lease}; mkdir -p "$OUT"
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/warpcache
export DLO_DATA_CACHE=/tmp/dlo-cache RAY_DISABLE_USAGE_STATS=1
CPU_DATA=${CPU_DATA:-out/cpu_fdlo}
GEN_S=${GEN_S:-160}; TRAIN_MIN=${TRAIN_MIN:-1.2}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
t0=$(date +%s)
# 1. Ray, one GPU actor, forwarddlo physics (SIGINT at the deadline commits finished units).
timeout -s INT -k 20 "$GEN_S" python -m dlo_data.cli generate --recipe forwarddlo \
  --episodes 64 --worlds 32 --device cuda --ray local --actors 1 --out /tmp/gpu_data \
  > "$OUT/gen.log" 2>&1; echo "generate rc=$?" | tee -a "$OUT/gen.log"
tail -c 600 "$OUT/gen.log"
DATA=$CPU_DATA
if python -c "import json,sys; m=json.load(open('/tmp/gpu_data/manifest.json')); sys.exit(0 if m['totals']['episodes']>=32 else 1)" 2>/dev/null; then
  DATA=/tmp/gpu_data
  python -m dlo_data.cli info /tmp/gpu_data | tee "$OUT/gpu_data_info.txt"
  python -m dlo_data.cli validate /tmp/gpu_data | tail -1 | tee -a "$OUT/gpu_data_info.txt"
fi
echo "gen stage $(( $(date +%s) - t0 )) s; training on $DATA"
# 2. Train on CUDA, time-boxed.
python -m dlo_data.cli train "$DATA" --out /tmp/run --device cuda --max-minutes "$TRAIN_MIN" \
  --quiet 2>&1 | tail -3 | tee "$OUT/train.txt"
# 3. Open loop, horizon 50, and planning throughput (Fig. 5A) on CUDA and CPU.
python -m dlo_data.cli eval /tmp/run "$DATA" --horizon 50 --device cuda --out "$OUT/eval" \
  2>&1 | tail -12 | tee "$OUT/eval.txt"
python benchmarks/planning.py --run /tmp/run --dataset "$DATA" --device cuda --device cpu \
  --tf32 --reps 30 --json "$OUT/planning.json" 2>&1 | tail -8 | tee "$OUT/planning.txt"
echo "total $(( $(date +%s) - t0 )) s"
