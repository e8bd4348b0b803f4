"""Open-loop evaluation and planning throughput, and the `dlo-data train` / `eval` commands as a
user runs them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from model_fixtures import one_thread_and_private_cache, write_fixture_dataset
from typer.testing import CliRunner

from dlo_data import open_dataset
from dlo_data.cli import app
from dlo_data.models.evaluate import open_loop, write_report
from dlo_data.models.forwarddlo import ForwardDLO
from dlo_data.models.planning import planning_throughput, straight_rope

_one_thread_and_private_cache = pytest.fixture(autouse=True, scope="module")(
    one_thread_and_private_cache
)


@pytest.fixture(scope="module")
def small_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fixture_dataset(tmp_path_factory.mktemp("fx") / "ds", episodes=8, t=6, seed=3)


class _Oracle(ForwardDLO):
    """Replays the truth: open-loop RMSE must then be 0 while the hold's is not."""

    def __init__(self, states: torch.Tensor) -> None:
        super().__init__()
        self.truth = states

    def rollout(self, s0, active, index, delta):  # type: ignore[no-untyped-def]
        return self.truth[: s0.shape[0], : active.shape[1] + 1]


def test_open_loop_scores_each_step_against_the_truth_and_the_hold(small_data: Path,
                                                                   tmp_path: Path) -> None:
    ds = open_dataset(small_data)
    eps = [ds.episode(int(e)) for e in ds.episode_ids]
    truth = torch.from_numpy(np.stack([e.states for e in eps]))
    res = open_loop(_Oracle(truth), small_data, horizon=50, batch_size=64)
    assert res.steps == list(range(1, 7)) and res.n == [8] * 6  # horizon capped at T = 6
    assert np.allclose(res.model_mm, 0.0, atol=1e-6)
    zoh_3 = np.mean([np.sqrt(((e.states[3] - e.states[0]) ** 2).mean()) * 1000 for e in eps])
    assert res.zoh_mm[2] == pytest.approx(zoh_3, rel=1e-5)
    assert all(z > 0 for z in res.zoh_mm)
    paths = write_report(res, tmp_path / "rep", "oracle")
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(paths["csv"].read_text().splitlines()) == 1 + 6
    assert json.loads(paths["json"].read_text())["episodes"] == 8


def test_open_loop_of_a_real_model_has_one_value_per_step(small_data: Path) -> None:
    res = open_loop(ForwardDLO(), small_data, horizon=4, episodes=[0, 1, 2])
    assert res.episodes == 3 and res.steps == [1, 2, 3, 4] and len(res.model_mm) == 4
    assert all(np.isfinite(res.model_mm)) and "model/zoh" in res.table()


def test_planning_throughput_counts_candidates_per_control_period() -> None:
    r = planning_throughput(ForwardDLO(), straight_rope(), batch=64, repetitions=3, warmup=1)
    assert r.batch == 64 and r.repetitions == 3 and r.mean_ms > 0
    assert r.candidates_per_period == pytest.approx(64 / 30 / (r.mean_ms / 1000), rel=1e-6)


def test_train_then_eval_from_the_command_line(small_data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    runner = CliRunner()
    r = runner.invoke(app, ["train", str(small_data), "--out", str(run), "--epochs", "2",
                            "--batch-size", "4", "--window", "3", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "one-step validation RMSE" in r.output and "zero-order hold" in r.output
    assert "budget ran out" not in r.output  # no time limit given: nothing to say
    assert r.output.count("training ForwardDLO on") == 1  # one opening line ...
    assert "epoch 1:" not in r.output  # ... and no line per epoch (they are in metrics.jsonl)
    assert {"last.pt", "best.pt", "metrics.jsonl", "config.json"} <= {p.name for p in
                                                                      run.iterdir()}
    epochs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in epochs if e["kind"] == "epoch"] == [1, 2]
    r = runner.invoke(app, ["eval", str(run), str(small_data), "--horizon", "5"])
    assert r.exit_code == 0, r.output
    assert "held-out episodes" in r.output and "model/zoh" in r.output
    assert (run / "eval" / "ds" / "rmse.png").exists()
    long = runner.invoke(app, ["eval", str(run), str(small_data), "--horizon", "500"])
    assert long.exit_code == 0 and "--horizon 500 cut to" in long.output
    last = long.output.split("cut to ")[1].split(":")[0]
    assert any(line.split()[:1] == [last] for line in long.output.splitlines())  # its own row
    again = runner.invoke(app, ["train", str(small_data), "--out", str(run)])
    assert again.exit_code != 0 and "--resume" in str(again.exception)  # DloDataError: exit 2
    more = runner.invoke(app, ["train", str(small_data), "--out", str(run), "--resume",
                               "--epochs", "3", "--max-minutes", "10", "--quiet"])
    assert more.exit_code == 0, more.output
    assert "note: the 3-epoch budget ran out" in more.output and "--resume" in more.output


def test_train_on_a_bad_dataset_leaves_no_run_folder(tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text("{")
    from dlo_data.errors import DloDataError

    res = CliRunner().invoke(app, ["train", str(bad), "--out", str(tmp_path / "run")])
    assert isinstance(res.exception, DloDataError) and res.exception.exit_code == 2
    assert "manifest is not valid JSON" in str(res.exception)
    assert not (tmp_path / "run").exists()
