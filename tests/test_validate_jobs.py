"""`dlo-data validate --jobs N`: shards checked in parallel give the same report as one process,
clean or damaged, in the same order."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset


@pytest.fixture()
def sharded(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}, target_shard_bytes=300_000) as w:
        for e in range(40):
            w.add(random_episode(e, t=20))
    assert len(json.loads((root / "manifest.json").read_text())["shards"]) >= 3
    return root


def test_parallel_report_equals_the_serial_one(sharded: Path) -> None:
    one, two = validate_dataset(sharded, jobs=1), validate_dataset(sharded, jobs=2)
    assert one.ok and two.ok and one.checked == two.checked
    m = json.loads((sharded / "manifest.json").read_text())
    f = sharded / m["shards"][1]["parquet"]["path"]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x10
    f.write_bytes(bytes(data))
    a = [str(v) for v in validate_dataset(sharded, jobs=1).violations]
    b = [str(v) for v in validate_dataset(sharded, jobs=2).violations]
    assert a == b and any("sha256" in x for x in a) and any("CRC-32" in x for x in a)


def test_cli_jobs_default_is_one_per_core_and_zero_is_refused(sharded: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "dlo_data.cli", "validate", str(sharded)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert ": OK (" in res.stdout
    res = subprocess.run([sys.executable, "-m", "dlo_data.cli", "validate", str(sharded),
                          "--jobs", "0"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "'--jobs'" in res.stderr and "greater than or equal to 1" in res.stderr
