#!/usr/bin/env bash
# Open a `dlo-data export --format lerobot` with the real LeRobotDataset (lerobot 0.7.1).
#
# lerobot 0.7.1 needs Python >= 3.12, so it lives in its own venv (pyenv's 3.12), built once
# and reused: $LEROBOT_VENV (default .cache/lerobot-venv). First build, measured on a 2-core
# CPU shared with other jobs: about 190 s and 6.1 GB (torch with CUDA wheels). Later runs:
# about 18 s.
# The export is written by this checkout with the default python (3.11); the venv only reads.
# Then tests/test_other_labs_lerobot.py: issue 35's three kinds of other labs' data, ingested,
# released and exported, read back equal through LeRobotDataset in this venv.
# If the venv cannot be built (no Python 3.12, offline, pip fails) the test SKIPs with a
# message and exit 0; a check that fails exits 1.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
VENV="${LEROBOT_VENV:-$PWD/.cache/lerobot-venv}"
PY="${PYTHON:-python}"

skip() { echo "SKIP test_lerobot: $*"; exit 0; }

if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import lerobot.datasets" 2>/dev/null; then
    root="$(pyenv root 2>/dev/null || true)"
    py312="$(ls -d "$root"/versions/3.12.*/bin/python 2>/dev/null | sort -V | tail -1 || true)"
    [ -n "$py312" ] || skip "no Python 3.12 (pyenv root '$root' has no versions/3.12.*)"
    rm -rf "$VENV"
    "$py312" -m venv "$VENV" || skip "could not create a venv with $py312"
    start=$(date +%s)
    if ! "$VENV/bin/pip" install -q "lerobot[dataset]==0.7.1" > "$VENV.pip.log" 2>&1; then
        rm -rf "$VENV"
        skip "pip could not install lerobot 0.7.1 (offline?); see $VENV.pip.log"
    fi
    echo "built $VENV in $(( $(date +%s) - start )) s ($(du -sh "$VENV" | cut -f1))"
fi

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
"$PY" - "$work" <<'PYEOF'
"""Write a small sim + real dataset, export it, record what LeRobot must see."""
import json
import sys
from pathlib import Path

import numpy as np

from dlo_data.export.lerobot import export_lerobot, to_nanoseconds
from dlo_data.store.reader import open_dataset
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode

work = Path(sys.argv[1])
with DatasetWriter(work / "ds", source={"kind": "mixed"}, write_mcap=False) as w:
    for e in range(6):
        src = "real" if e % 2 else "sim"
        ep = random_episode(e, 3 + e % 3, seed=9, source=src, rope_id=src)
        ep.timestamps = 1766390400.0 + 60.0 * e + 0.001 * np.arange(len(ep.states)) + 1e-6
        w.add(ep)  # absolute Unix times: LeRobot's float32 would collapse them
info = export_lerobot(work / "ds", work / "lr")
ds = open_dataset(work / "ds")
eps = [ds.episode(e) for e in sorted(ds.episode_ids)]
expect = {
    "frames": info["total_frames"], "episodes": info["total_episodes"], "fps": info["fps"],
    "states": [ep.states.reshape(len(ep.states), -1).tolist() for ep in eps],
    "timestamps": [ep.timestamps.tolist() for ep in eps],
    "timestamps_ns": [to_nanoseconds(ep.timestamps).tolist() for ep in eps],
    "is_real": [ep.source == "real" for ep in eps],
}
(work / "expect.json").write_text(json.dumps(expect))
PYEOF

"$VENV/bin/python" - "$work" <<'PYEOF'
"""Open the export with lerobot's own LeRobotDataset and compare every frame."""
import json
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

work = Path(sys.argv[1])
want = json.loads((work / "expect.json").read_text())
ds = LeRobotDataset("local/dlo-rope", root=work / "lr")
assert len(ds) == want["frames"] and ds.num_episodes == want["episodes"], (len(ds), ds.num_episodes)
assert ds.fps == want["fps"]
k = 0
for e, states in enumerate(want["states"]):
    for t, state in enumerate(states):
        item = ds[k]
        assert int(item["episode_index"]) == e and int(item["frame_index"]) == t
        assert torch.equal(item["observation.state"], torch.tensor(state, dtype=torch.float32))
        ns = item["dlo.timestamp_ns"]  # float64 scalars come out float32: the int64 is exact
        assert ns.dtype == torch.int64 and int(ns) == want["timestamps_ns"][e][t]
        assert abs(int(ns) / 1e9 - want["timestamps"][e][t]) < 1e-6
        assert bool(item["dlo.is_real"]) == want["is_real"][e]
        assert abs(float(item["timestamp"]) - t / ds.fps) < 1e-6
        assert tuple(item["action"].shape) == (8,) and "rope" in item["task"]
        k += 1
loader = torch.utils.data.DataLoader(ds, batch_size=4)
assert sum(len(b["index"]) for b in loader) == want["frames"]
print(f"test_lerobot: OK, LeRobotDataset (lerobot 0.7.1) read {k} frames of "
      f"{ds.num_episodes} episodes, states bit for bit, sim/real by dlo.is_real, "
      "absolute times to the nanosecond by dlo.timestamp_ns")
PYEOF

# issue 35's three kinds of other labs' data through LeRobotDataset, in the venv above
DLO_DATA_LEROBOT_PYTHON="$VENV/bin/python" "$PY" -m pytest -q -p no:cacheprovider \
    tests/test_other_labs_lerobot.py
