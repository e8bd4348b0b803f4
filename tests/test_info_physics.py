"""`dlo-data info --physics`: the physics summary of a generated dataset, through the CLI.

It replaced the dataset summary script that `scripts/` used to hold; the figures pinned below
for `tests/data/newton_short` are the ones that script printed on main, and the counts and
medians are checked again straight from the Parquet files with pyarrow (not through the store's
reader).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dlo_data import DatasetWriter
from dlo_data.synthetic import random_episode

NEWTON_SHORT = Path(__file__).parent / "data" / "newton_short"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dlo_data.cli", "info", *args],
                          capture_output=True, text=True, timeout=120)


def test_physics_lines_of_an_old_generated_dataset():
    out = _cli("--physics", str(NEWTON_SHORT))
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "grasp error    median 1.90 mm  p95 14.03  max 37.65  (n=386)" in lines
    assert "settle         mean 1.237 s  median 0.600  p90 2.600  timed out 2.19 %" in lines
    assert "max motion     at record: median 0.0154 mm  max 0.3110" in lines
    assert ("  regenerated: episode 17, attempt 1, sub_seed [0, 17, 1], reason neighbouring "
            "segments pulled apart") in lines
    assert "episodes       40   transitions 320   shards 12" in lines  # the summary as before
    plain = _cli(str(NEWTON_SHORT)).stdout
    assert "grasp error" not in plain and "settle " not in plain  # only with --physics


def test_physics_json_agrees_with_the_parquet_files():
    out = _cli("--physics", "--json", str(NEWTON_SHORT))
    assert out.returncode == 0, out.stderr
    p = json.loads(out.stdout)["physics"]
    cols = ["step", "left_target_error", "right_target_error", "settle_time", "max_motion"]
    t = pq.ParquetDataset(sorted((NEWTON_SHORT / "data").glob("*.parquet"))).read(columns=cols)
    err = np.concatenate([t.column(c).to_numpy(zero_copy_only=False).astype(float)
                          for c in ("left_target_error", "right_target_error")])
    err = err[np.isfinite(err)]
    assert p["grasp_error_mm"]["n"] == err.size == 386
    assert p["grasp_error_mm"]["median"] == pytest.approx(1e3 * np.median(err))
    settle = t.column("settle_time").to_numpy(zero_copy_only=False).astype(float)
    settle = settle[np.isfinite(settle)]
    assert p["settle_s"]["n"] == settle.size == 320  # one per transition, none on last rows
    assert p["settle_s"]["mean"] == pytest.approx(settle.mean())
    assert p["events"]["regenerated"]["count"] == 1


def test_a_dataset_without_grasp_diagnostics_says_so(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(3):
            w.add(random_episode(e, t=6))  # settle times only, no grasp or motion figures
    out = _cli("--physics", str(root))
    assert out.returncode == 0, out.stderr
    assert "grasp error    none recorded" in out.stdout
    assert "max motion     none recorded" in out.stdout
    assert "settle         mean " in out.stdout and "timed out 0.00 %" in out.stdout


def test_damaged_shards_are_not_read_for_physics(tmp_path):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(NEWTON_SHORT, root)
    shard = sorted((root / "data").glob("*.parquet"))[0]
    shard.write_bytes(shard.read_bytes()[:-100])
    out = _cli("--physics", str(root))
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert "physics        not read: the shard files have problems" in out.stdout
    assert json.loads(_cli("--physics", "--json", str(root)).stdout)["physics"] is None
