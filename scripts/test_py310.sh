#!/usr/bin/env bash
# The oldest Python that `requires-python` allows (3.10): install the core package there (no
# extras: the store, the reader, the CLI) and run the tests that need nothing more, so a
# 3.11-only construct (`import tomllib`, say) cannot slip in unseen.
#
# The venv is built once and reused: $PY310_VENV (default .cache/py310-venv). First build on a
# 2-core CPU: about a minute (numpy, pyarrow, mcap, zstandard, typer, tqdm, tomli, pytest).
# Without a Python 3.10 (pyenv) or without a package index the check SKIPs with a message and
# exit 0; a failing test exits 1.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${PY310_VENV:-$PWD/.cache/py310-venv}"
skip() { echo "SKIP test_py310: $*"; exit 0; }

if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import dlo_data, pytest" 2>/dev/null
then
    root="$(pyenv root 2>/dev/null || true)"
    py310="$(ls -d "$root"/versions/3.10.*/bin/python 2>/dev/null | sort -V | tail -1 || true)"
    [ -n "$py310" ] || skip "no Python 3.10 (pyenv root '$root' has no versions/3.10.*)"
    rm -rf "$VENV"
    "$py310" -m venv "$VENV" || skip "could not create a venv with $py310"
    if ! "$VENV/bin/pip" install -q -e . pytest > "$VENV.pip.log" 2>&1; then
        rm -rf "$VENV"
        skip "pip could not install the core package on 3.10 (offline?); see $VENV.pip.log"
    fi
fi
"$VENV/bin/python" -c "import sys; assert sys.version_info[:2] == (3, 10), sys.version"
# the core: store round trip and faults, manifest checks, checksums, locks, the CLI, recipes
# (tomli), the synthetic data the other tests build on; tests needing an extra skip themselves
"$VENV/bin/python" -m pytest -q -p no:cacheprovider \
    tests/test_store_roundtrip.py tests/test_store_faults.py tests/test_store_row_groups.py \
    tests/test_validate_manifest.py tests/test_store_lock.py tests/test_core_cli.py
"$VENV/bin/python" -c "
from dlo_data.sim.recipe import load_recipe
r = load_recipe('forwarddlo')
print('python 3.10: core tests pass; recipe', r.name, 'parses (tomli)')"
