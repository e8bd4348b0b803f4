"""The data-scaling run as a user drives it: nested training shares, the same test episodes,
the table and figure that put the runs beside the hold and the paper (scripts/science_proof.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from model_fixtures import one_thread_and_private_cache, write_fixture_dataset
from typer.testing import CliRunner

from dlo_data.cli import app
from dlo_data.errors import DloDataError
from dlo_data.models import scaling
from dlo_data.models.train import training_share

runner = CliRunner()
_threads = pytest.fixture(scope="module", autouse=True)(one_thread_and_private_cache)


def test_training_shares_are_nested_seeded_and_never_empty():
    ids = list(range(100, 300))
    one, ten, full = (training_share(ids, f, 0) for f in (0.01, 0.1, 1.0))
    assert len(one) == 2 and len(ten) == 20 and full == ids
    assert set(one) <= set(ten) <= set(ids)
    assert training_share(ids, 0.1, 0) == ten and training_share(ids, 0.1, 1) != ten
    assert training_share(ids[:3], 0.01, 0) and len(training_share(ids[:3], 0.01, 0)) == 1
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(DloDataError, match="train-fraction"):
            training_share(ids, bad, 0)


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("scaling")
    data = write_fixture_dataset(tmp / "data", 40, 6)
    rel = tmp / "rel"
    res = runner.invoke(app, ["release", str(data), "--out", str(rel), "--test-share", "0.25",
                              "--val-share", "0.1", "--no-mcap", "--no-figures"])
    assert res.exit_code == 0, res.output
    return rel


def test_share_runs_are_scored_on_the_same_test_split_and_tabled(release, tmp_path):
    points = []
    test_ids = None
    for f in (1.0, 0.25):
        run, ev = tmp_path / f"run-{f:g}", tmp_path / f"eval-{f:g}"
        res = runner.invoke(app, ["train", str(release), "--out", str(run), "--max-steps", "6",
                                  "--train-fraction", f"{f:g}", "--quiet"])
        assert res.exit_code == 0, res.output
        res = runner.invoke(app, ["eval", str(run), str(release), "--episodes", "test",
                                  "--horizon", "6", "--out", str(ev)])
        assert res.exit_code == 0, res.output
        assert "test-split episodes" in res.output
        report = json.loads((ev / "rmse.json").read_text())
        test_ids = test_ids or report["episodes"]
        assert report["episodes"] == test_ids == 10  # same held-out set for every share
        import torch

        split = torch.load(run / "last.pt", weights_only=False)["split"]
        rows = json.loads((release / "manifest.json").read_text())["episodes"]
        per = dict(zip(rows["id"], rows["rows"]))
        points.append(scaling.point(run, ev / "rmse.json",
                                    sum(per[e] - 1 for e in split["train"])))
    full, quarter = points
    assert quarter.train_transitions < full.train_transitions
    assert quarter.train_episodes == round(0.25 * full.train_episodes)
    assert set(full.rmse_mm) == {1} and np.isfinite(full.rmse_mm[1])  # horizon 6: t = 1 only
    paths = scaling.write(points, tmp_path / "report")
    md = paths["md"].read_text()
    assert md.count("\n| ") == 2 and "paper's regime" in md  # a row per run
    assert paths["png"].stat().st_size > 10_000
    assert scaling.paper_regime_hours(full) > 0


def test_eval_on_a_test_split_needs_a_release(tmp_path):
    data = write_fixture_dataset(tmp_path / "plain", 6, 4)
    run = tmp_path / "run"
    assert runner.invoke(app, ["train", str(data), "--out", str(run), "--max-steps", "1",
                               "--quiet"]).exit_code == 0
    res = runner.invoke(app, ["eval", str(run), str(data), "--episodes", "test"])
    assert res.exit_code != 0 and isinstance(res.exception, DloDataError)
    assert "release" in str(res.exception)
