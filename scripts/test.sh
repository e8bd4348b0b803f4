#!/usr/bin/env bash
# The test command (README; CI's .ci/run runs it with DLO_DATA_TEST_LEROBOT=1): install every
# extra, then run the whole suite, slow tests included, printing the 15 slowest tests at the end;
# then the core on Python 3.10, the oldest requires-python allows (scripts/test_py310.sh), and,
# when DLO_DATA_TEST_LEROBOT=1, the LeRobot 0.7.1 check (scripts/test_lerobot.sh), which needs
# Python 3.12 and so its own ~6 GB venv.
# Caches stay inside the checkout (Warp kernels, HF datasets, our loader caches, Playwright's
# browser) so a run never depends on, or fills, the home folder; HF stays offline (the tests
# build their own data).
# The viewer's browser test needs a Chromium. This script never upgrades a system package for
# it: it uses a chromium on PATH; else Playwright's own build, downloaded into the checkout's
# cache (no root); else, as root with apt-get, Debian's chromium, but only when apt would
# install it without upgrading any installed package. Otherwise that test is skipped and says why.
set -euo pipefail
cd "$(dirname "$0")/.."
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/.cache/warp}"
export HF_DATASETS_CACHE="${HF_DATASETS_CACHE:-$PWD/.cache/hf}"
export DLO_DATA_CACHE="${DLO_DATA_CACHE:-$PWD/.cache/dlo-data}"
export PLAYWRIGHT_BROWSERS_PATH="${PLAYWRIGHT_BROWSERS_PATH:-$PWD/.cache/ms-playwright}"
export HF_HUB_OFFLINE=1
note() { echo "test.sh: $*"; }

python3 -m pip install -q -e ".[all]"

# a Chromium for the viewer's browser test, without touching installed system packages
# (sets DLO_DATA_CHROMIUM when it finds or installs one outside PATH)
source scripts/find_chromium.sh

# -- what the suite cannot cover here, said before it runs (pytest's -ra lists them again) --
shared="$(cd .. && pwd)/shared/data"
if [ ! -d "$shared" ]; then
    note "real-photo perception tests will SKIP: public test data not found at $shared" \
         "(mBEST S1 img000-049 with masks and TrackDLO rope.png; see docs/ingest.md)"
fi
if ! python3 -c "import lerobot" 2>/dev/null; then
    note "2 release tests that open a release with lerobot will SKIP: lerobot is not in [all]" \
         "(it needs Python 3.12); scripts/test_lerobot.sh checks the LeRobot export in its" \
         "own venv"
fi

python3 -m pytest -q --durations=15 "$@"
# the Triton belief recursion's kernels under Triton's CPU interpreter (torch's Linux wheels bring
# triton; without it the file skips and says so): in the main run they skip, as no GPU is here
if python3 -c "import triton" 2>/dev/null; then
    TRITON_INTERPRET=1 python3 -m pytest -q -p no:cacheprovider tests/test_models_belief_triton.py
else
    note "SKIP the Triton recursion's interpreter tests: triton does not import"
fi
# the oldest Python requires-python allows: the core package and its tests on 3.10
bash scripts/test_py310.sh
# LeRobot 0.7.1 needs Python 3.12: its check builds its own venv (~6 GB, built once, reused)
if [ "${DLO_DATA_TEST_LEROBOT:-0}" = 1 ]; then
    bash scripts/test_lerobot.sh
else
    note "SKIP test_lerobot: it builds a ~6 GB Python 3.12 venv for lerobot 0.7.1; set" \
         "DLO_DATA_TEST_LEROBOT=1 to run it (CI does)"
fi
