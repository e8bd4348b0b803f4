#!/usr/bin/env bash
# The test command (README, and exactly what CI's .ci/run runs): install every extra, then run
# the whole suite, slow tests included, printing the 15 slowest tests at the end; then the LeRobot
# 0.7.1 check (scripts/test_lerobot.sh), which needs Python 3.12 and so its own venv, and the core
# on Python 3.10, the oldest requires-python allows (scripts/test_py310.sh).
# Caches stay inside the checkout (Warp kernels, HF datasets, our loader caches) so a run never
# depends on, or fills, the home folder; HF stays offline (the tests build their own data).
# The viewer's browser test drives Debian's Chromium: installed here when missing and we are
# root (CI); otherwise that one test says how to install it and is skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/.cache/warp}"
export HF_DATASETS_CACHE="${HF_DATASETS_CACHE:-$PWD/.cache/hf}"
export DLO_DATA_CACHE="${DLO_DATA_CACHE:-$PWD/.cache/dlo-data}"
export HF_HUB_OFFLINE=1
if ! command -v chromium >/dev/null 2>&1 && [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
python3 -m pip install -q -e ".[all]"
python3 -m pytest -q --durations=15 "$@"
# LeRobot 0.7.1 needs Python 3.12: its check runs in its own venv (built once, then reused)
bash scripts/test_lerobot.sh
# the oldest Python requires-python allows: the core package and its tests on 3.10
bash scripts/test_py310.sh
