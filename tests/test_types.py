"""The store and the modules it builds on type-check clean under mypy (config: pyproject.toml).

Run as a test so CI's one test command covers it; skipped where mypy is not installed (it is in
the `dev` extra).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CHECKED = ["dlo_data/store", "dlo_data/records.py", "dlo_data/schema.py", "dlo_data/checks.py",
           "dlo_data/actions.py", "dlo_data/opener.py", "dlo_data/urls.py"]


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mypy") is None, reason="needs mypy (extra 'dev')")
def test_store_records_schema_and_checks_type_check(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path / "mypy"), *CHECKED],
        cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success: no issues found" in res.stdout
