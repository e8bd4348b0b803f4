#!/usr/bin/env bash
# GPU calls (each under 10 minutes) that measure where generation time goes and what the fused
# solver path gains (docs/generate.md, 'The fused solver path'). Every figure is written under $OUT as it comes (tee), so a call cut
# off still returns what it measured. Stages (STAGES, in this order; one call can run several):
#   bench    benchmarks/generate.py, the W table for each solver path (PATHS, BENCH_W, BENCH_S)
#   profile  benchmarks/profile_generate.py: per-kernel time, launches per substep (KERNEL_W)
#   slots    benchmarks/contact_slots.py: contacts per world and per body (SLOT_W, 600 frames)
#   fidelity benchmarks/stiffness.py --compare solver.path=fused: the same grasps on both paths
#   ncu      occupancy and memory throughput of the top Newton kernels and the fused kernel
# Packages: tools/device/gpu_pack.sh here, then (machine warm between calls, /tmp survives them):
#   call 1, carry [.gpu3/site.part.00, .gpu3/deps]:
#     mkdir -p /tmp/parts && cp .gpu3/site.part.00 /tmp/parts/ && cp -r .gpu3/deps /tmp/parts/
#   call 2, carry [.gpu3/site.part.01]:
#     cp .gpu3/site.part.01 /tmp/parts/ && STAGES=bench bash tools/device/gpu_speed.sh
# (.gpu4, from RAY=0 DEST=.gpu4 tools/device/gpu_pack.sh, is the same without Ray: 2 x 44 MB)
#   later calls of the lease: STAGES="profile slots" bash tools/device/gpu_speed.sh, ...
# The first Newton run on a bare machine compiles its kernels (~100 s); the cache is in /tmp.
set -uo pipefail
cd "$(dirname "$0")/../.."
. tools/device/gpu_install.sh
OUT=${OUT:-out/gpu-speed}; mkdir -p "$OUT"
STAGES=${STAGES:-bench profile slots}; PATHS=${PATHS:-newton fused}; PROFILE_PATHS=${PROFILE_PATHS:-$PATHS}
KERNEL_W=${KERNEL_W-2048}; SLOT_W=${SLOT_W-2048}
BENCH_W=${BENCH_W-512 2048 8192}; BENCH_S=${BENCH_S:-30}
FID_EPISODES=${FID_EPISODES:-256}; FID_T=${FID_T:-8}
RECIPE=${RECIPE:-forwarddlo}
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
quiet() { grep -v "Warning\|pipeline = \|warnings.warn"; }
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader | tee -a "$OUT/gpu.txt"
for stage in $STAGES; do
  case $stage in
  bench)
    for p in $PATHS; do
      stamp "bench path=$p W=$BENCH_W" | tee -a "$OUT/bench.txt"
      timeout "${BENCH_TO:-400}" python benchmarks/generate.py --device cuda:0 --worlds $BENCH_W \
        --seconds "$BENCH_S" --recipe "$RECIPE" --set solver.path="$p" 2>&1 | quiet \
        | tee -a "$OUT/bench.txt"
    done ;;
  profile)
    for p in $PROFILE_PATHS; do for w in $KERNEL_W; do
      stamp "profile path=$p W=$w" | tee -a "$OUT/profile.txt"
      timeout "${PROFILE_TO:-150}" python benchmarks/profile_generate.py --device cuda:0 --worlds "$w" \
        --frames 5 --recipe "$RECIPE" --set solver.path="$p" 2>&1 | quiet \
        | tee -a "$OUT/profile.txt"
    done; done ;;
  slots)
    for w in $SLOT_W; do
      stamp "contact slots W=$w" | tee -a "$OUT/slots.txt"
      timeout 150 python benchmarks/contact_slots.py --device cuda:0 --worlds "$w" \
        --frames 600 --recipe "$RECIPE" 2>&1 | quiet | tee -a "$OUT/slots.txt"
    done ;;
  fidelity)
    stamp "fidelity $FID_EPISODES episodes x $FID_T transitions" | tee -a "$OUT/fidelity.txt"
    timeout "${FID_TO:-400}" python benchmarks/stiffness.py --device cuda:0 --episodes "$FID_EPISODES" \
      --transitions "$FID_T" --compare solver.path=newton --compare solver.path=fused 2>&1 \
      | quiet | tee -a "$OUT/fidelity.txt" ;;
  ncu)
    for p in $PATHS; do
      stamp "ncu path=$p" | tee -a "$OUT/ncu.txt"
      timeout 240 ncu --target-processes all \
        -k "regex:solve_rigid_body|accumulate_body_body_contacts_per_body|update_duals_body_body|update_duals_joint|fused_iterations" \
        --launch-skip 200 --launch-count 5 --section SpeedOfLight --section Occupancy \
        --section LaunchStats --section MemoryWorkloadAnalysis \
        python benchmarks/profile_generate.py --device cuda:0 --worlds 2048 --frames 1 \
        --recipe "$RECIPE" --set solver.path="$p" >> "$OUT/ncu.txt" 2>&1
    done
    grep -E "^  [a-z_]+.*\(|Duration|Memory Throughput|DRAM Throughput|Compute \(SM\) Throughput|Achieved Occupancy|Theoretical Occupancy|Registers Per Thread|Block Size|Grid Size|L1/TEX Hit|L2 Hit" \
      "$OUT/ncu.txt" | head -150 ;;
  esac
done
stamp "done"
