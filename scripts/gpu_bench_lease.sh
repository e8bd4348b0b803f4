#!/usr/bin/env bash
# One GPU call for issue 3 (about 6 minutes): per-kernel profile of a generation frame, then the
# throughput table of benchmarks/generate.py for W = 64 .. 8192 (16384 if time is left).
# Packages: scripts/gpu_install.sh. Reports go to $OUT.
set -uo pipefail
cd "$(dirname "$0")/.."
. scripts/gpu_install.sh
OUT=${OUT:-out/gpu-bench}; mkdir -p "$OUT"
BUDGET=${BUDGET:-330}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
t0=$(date +%s)
timeout 170 python benchmarks/profile_generate.py --device cuda:0 --worlds 2048 --frames 5 \
  2>&1 | grep -v "Warning\|pipeline = " | tee "$OUT/profile.txt"
echo "profile done at $(( $(date +%s) - t0 )) s"
timeout 230 python benchmarks/generate.py --device cuda:0 --worlds 64 512 2048 8192 \
  --seconds 25 2>&1 | grep -v "Warning\|pipeline = " | tee "$OUT/bench.txt"
echo "bench done at $(( $(date +%s) - t0 )) s"
left=$(( BUDGET - $(date +%s) + t0 ))
if (( left > 75 )); then
  timeout $(( left )) python benchmarks/generate.py --device cuda:0 --worlds 16384 \
    --seconds 30 2>&1 | grep -v "Warning\|pipeline = " | tee "$OUT/bench16k.txt"
fi
echo "total $(( $(date +%s) - t0 )) s"
