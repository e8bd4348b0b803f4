"""benchmarks/full_scale.py at a tiny size: every chosen step runs in its own process, the table
has peak RSS and anchors, a failing step is reported as failed and the run goes on."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_tiny_rehearsal_runs_and_reports_failures(tmp_path: Path) -> None:
    out, md = tmp_path / "work", tmp_path / "table.md"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    # verify without a release fails; the run must go on to the loader and phi steps
    r = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "full_scale.py"), "--episodes", "12",
         "--out", str(out), "--keep", "--markdown", str(md), "--steps", "write", "info",
         "verify", "loader", "phi"],
        capture_output=True, text=True, env=env, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    text = md.read_text()
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| step")}
    assert {"write (Parquet + MCAP)", "info", "verify", "loader: column cache build",
            "epoch TransitionDataset", "epoch WindowDataset(10)",
            "phi features (batch 4096)"} <= set(rows)
    assert "failed: exit" in rows["verify"]
    assert "MiB" in rows["write (Parquet + MCAP)"] and "pq.write_table" in rows[
        "write (Parquet + MCAP)"]
    assert "index_select in RAM" in rows["epoch TransitionDataset"]
    assert "(est.)" in rows["epoch TransitionDataset"]  # 12 episodes: judged on an estimate
    # the data is real: the manifest says synthetic, and the epoch saw every transition
    manifest = json.loads((out / "ds" / "manifest.json").read_text())
    assert manifest["source"]["kind"] == "synthetic" and "NOT physics" in manifest["source"][
        "note"]
    got = json.loads((out / "results" / "epoch_transitions.json").read_text())
    assert got["items"] == 12 * 56
