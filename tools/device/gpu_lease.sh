#!/usr/bin/env bash
# One GPU call, time-boxed (under 10 minutes): the Ray GPU-actor generation path (`generate --ray`
# with one actor per GPU) makes a Newton dataset, then the ForwardDLO reference trainer, open-loop
# evaluation and planning throughput run on CUDA (figures in docs/models.md). Packages:
# tools/device/gpu_pack.sh here, then two device calls back to back (the machine stays warm ~30 s
# between calls; /tmp survives them):
#   call 1, carry [.gpu3/site.part.00, .gpu3/deps]:
#     mkdir -p /tmp/parts && cp .gpu3/site.part.00 /tmp/parts/ && cp -r .gpu3/deps /tmp/parts/
#   call 2, carry [.gpu3/site.part.01, a CPU dataset to fall back on]:
#     cp .gpu3/site.part.01 /tmp/parts/ && CPU_DATA=... bash tools/device/gpu_lease.sh ...
# Run it as
#   bash tools/device/gpu_lease.sh 2>&1 | tee $OUT/lease.log
# Shortest check of the Ray GPU-actor path (about 150 s after install): the forwarddlo
# physics in 3-transition episodes, 512 of them on 256 worlds of one actor (one unit since units
# became 4 rounds of worlds; 2026-12-13 it ran as two, the first done in 128 s cold), with the
# actors' own log lines (start-up, world build, frames every 30 s, unit time) returned
# in $OUT/raylogs.txt:
#   STAGES=gen PROFILE=0 BENCH_WORLDS= RECIPE=quick EPISODES=512 WORLDS=256 GEN_S=150 \
#     MIN_EPISODES=1 bash tools/device/gpu_lease.sh 2>&1 | tee $OUT/lease.log
#   EPISODES (512) WORLDS (512: one Ray unit of 512 episodes on one actor) GEN_S (330). A batch
#   of 512 took ~160 s on an H200 (181 tr/s); a cold actor needs ~100 s more for kernel compile
#   and world building (H100, 2026-12-13). On that H100, W = 256, forwarddlo: 256-episode units
#   took 195-206 s warm; the short check above finished its first unit in 128 s, cold (103 s of
#   them world build and kernel compile)
#   EPOCHS (100000: the time box ends training; 200, the paper's, ends it at once on a small set)
#   BENCH_WORLDS (64 512 2048 8192: benchmarks/generate.py, BENCH_S=15 s each; empty to skip)
#   BUDGET (575 s: training gets what the rest leaves, less ~70 s for eval and planning)
#   CPU_DATA (a CPU-made dataset to fall back on)
#   DEVICE (cuda; cpu for a dry run of this script on a machine without a GPU), RECIPE
#   (forwarddlo), HORIZON (50), MIN_EPISODES (64: fewer made on the GPU means fall back)
#   STAGES ("gen train"): "gen" and "train" in two calls of one lease (/tmp survives between
#   them) keep the first call's results even if the machine is taken back during the second
#   RESUME (0): 1 continues the training run of an earlier call of this lease (/tmp/run)
set -uo pipefail
cd "$(dirname "$0")/../.."
. tools/device/gpu_install.sh
OUT=${OUT:-out/gpu-lease}; mkdir -p "$OUT"
TXT=/tmp/lease; mkdir -p "$TXT"  # small reports (the device returns at most 8 files)
CPU_DATA=${CPU_DATA:-out/cpu_fdlo}
GEN_S=${GEN_S:-330}; BUDGET=${BUDGET:-575}
EPISODES=${EPISODES:-512}; WORLDS=${WORLDS:-512}; EPOCHS=${EPOCHS:-100000}
BENCH_WORLDS=${BENCH_WORLDS-64 512 2048 8192}; BENCH_S=${BENCH_S:-15}
RECIPE=${RECIPE:-forwarddlo}; HORIZON=${HORIZON:-50}; MIN_EPISODES=${MIN_EPISODES:-64}
STAGES=${STAGES:-gen train}
[[ $STAGES == *gen* ]] && rm -rf /tmp/gpu_data /tmp/gpu_data1
RESUME=${RESUME:-0}
[[ $RESUME == 1 ]] || rm -rf /tmp/run
rm -rf "$OUT/eval"
DEVICE=${DEVICE:-cuda}; DEV0=$DEVICE; [[ $DEVICE == cuda ]] && DEV0=cuda:0
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee "$TXT/gpu.txt"
t0=$(date +%s)
episodes() { python -c "import json; print(json.load(open('$1/manifest.json'))['totals']['episodes'])" 2>/dev/null || echo 0; }
DATA=/tmp/gpu_data; gen_s=0
(( $(episodes /tmp/gpu_data) >= MIN_EPISODES )) || DATA=/tmp/gpu_data1
(( $(episodes "$DATA") >= MIN_EPISODES )) || DATA=$CPU_DATA
if [[ $STAGES == *gen* ]]; then
  # 1. Ray, one GPU actor, forwarddlo physics (SIGINT at the deadline commits finished units).
  timeout -s INT -k 20 "$GEN_S" python -m dlo_data.cli generate --recipe "$RECIPE" \
    --episodes "$EPISODES" --worlds "$WORLDS" --device "$DEVICE" --ray local --actors 1 \
    --out /tmp/gpu_data > "$OUT/gen.log" 2>&1; echo "generate (ray) rc=$?" | tee -a "$OUT/gen.log"
  tail -c 800 "$OUT/gen.log"
  # what the actors said (log_to_driver is off): their own lines, errors, Ray's raylet view
  { for f in /tmp/ray/session_latest/logs/worker-*.err /tmp/ray/session_latest/logs/worker-*.out \
      /tmp/ray/session_latest/logs/raylet.out; do
      [[ -s $f ]] && { echo "== $f"; tail -c 4000 "$f"; }; done; } > "$OUT/raylogs.txt" 2>&1
  grep -h "dlo-data worker\|Error\|error" "$OUT/raylogs.txt" | grep -v "store.cc" | tail -25
  gen_s=$(( $(date +%s) - t0 ))
  DATA=/tmp/gpu_data
  if (( $(episodes /tmp/gpu_data) < MIN_EPISODES )); then
    # Ray failed: still make a GPU dataset, without Ray, in what is left of the generation budget
    left=$(( GEN_S + 60 - gen_s ))
    if (( left > 120 )); then
      timeout -s INT -k 20 "$left" python -m dlo_data.cli generate --recipe "$RECIPE" \
        --episodes "$WORLDS" --worlds "$WORLDS" --device "$DEV0" --out /tmp/gpu_data1 \
        > "$TXT/gen1.log" 2>&1; echo "generate (plain) rc=$?" | tee -a "$TXT/gen1.log"
      tail -c 400 "$TXT/gen1.log"
    fi
    DATA=/tmp/gpu_data1
    (( $(episodes /tmp/gpu_data1) >= MIN_EPISODES )) || DATA=$CPU_DATA
  fi
  if [[ $DATA != "$CPU_DATA" ]]; then
    python -m dlo_data.cli info --physics "$DATA" > "$TXT/gpu_data_info.txt" 2>&1
    python -m dlo_data.cli validate "$DATA" 2>&1 | tail -2 >> "$TXT/gpu_data_info.txt"
    cat "$TXT/gpu_data_info.txt"
  fi
  # Where a generation frame's GPU time goes (the per-kernel split of docs/generate.md; the goal is
  # 1,350 transitions/s, the full forwarddlo recipe in 30 min on one H100), with the kernels the
  # actor just compiled.
  [[ ${PROFILE:-1} == 1 ]] && timeout 90 python benchmarks/profile_generate.py --device "$DEV0" \
    --worlds 2048 --frames 5 --recipe "$RECIPE" 2>&1 | grep -v "Warning\|pipeline = " | tee "$TXT/profile.txt"
  if [[ -n $BENCH_WORLDS ]]; then
    timeout 150 python benchmarks/generate.py --device "$DEV0" --worlds $BENCH_WORLDS --seconds "$BENCH_S" \
      --recipe "$RECIPE" \
      2>&1 | grep -v "Warning\|pipeline = " | tee "$TXT/bench.txt"
  fi
fi
echo "gen stage $(( $(date +%s) - t0 )) s; data $DATA"
[[ $STAGES == *train* ]] || exit 0
# 2. Train on CUDA, time-boxed by what is left of the call.
train_s=$(( BUDGET - 70 - $(date +%s) + t0 )); (( train_s < 90 )) && train_s=90
TRAIN_MIN=$(python -c "print($train_s / 60)"); echo "training for $train_s s"
python -m dlo_data.cli train "$DATA" --out /tmp/run --device "$DEVICE" --max-minutes "$TRAIN_MIN" --epochs "$EPOCHS" \
  $([[ $RESUME == 1 ]] && echo --resume) --quiet 2>&1 | tail -3 | tee "$TXT/train.txt"
python -c "import json; L=[json.loads(l) for l in open('/tmp/run/metrics.jsonl')]; print(len(L), 'log lines; last:', L[-1])" 2>&1 | tee -a "$TXT/train.txt"
# 3. Open loop, horizon 50, and planning throughput (Fig. 5A) on CUDA and CPU.
python -m dlo_data.cli eval /tmp/run "$DATA" --horizon "$HORIZON" --device "$DEVICE" --out "$OUT/eval" \
  2>&1 | tail -14 | tee "$TXT/eval.txt"
python benchmarks/planning.py --run /tmp/run --dataset "$DATA" --device "$DEVICE" --device cpu \
  --tf32 --reps 30 --json "$OUT/planning.json" 2>&1 | tail -8 | tee "$TXT/planning.txt"
cp /tmp/run/metrics.jsonl "$OUT/" 2>/dev/null
echo "total $(( $(date +%s) - t0 )) s (generation stage $gen_s s)"
