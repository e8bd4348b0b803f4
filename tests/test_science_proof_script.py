"""scripts/science_proof.py survives slow or failed stops and says what it ran on.

On the GPU run of 2026-12-22 generate ignored SIGINT for 120 s, was killed (-9), and the script
stopped with an error although 1,858 episodes were committed; it had to be resumed by hand. A
generate stage that committed episodes goes on, however it ended; the report names the card,
the code commit, the data size and the minutes of each stage.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import signal
import sys
import time
from pathlib import Path

import pytest

from dlo_data import DatasetWriter
from dlo_data.synthetic import random_episode

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sp():
    spec = importlib.util.spec_from_file_location("science_proof",
                                                  REPO / "scripts" / "science_proof.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _args(**kw) -> argparse.Namespace:
    base = dict(recipe="quick", episodes=4, device="cpu", worlds=2, solver_path="newton",
                gen_minutes=1.0)
    return argparse.Namespace(**{**base, **kw})


def _dataset(root: Path, n: int) -> Path:
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(n):
            w.add(random_episode(e, t=4, seed=1))
    return root


@pytest.mark.parametrize("rc", [-signal.SIGKILL, 1, 130])
def test_a_generate_that_committed_episodes_goes_on_however_it_ended(rc, sp, monkeypatch,
                                                                     tmp_path, capsys):
    data = _dataset(tmp_path / "data", 3)
    monkeypatch.setattr(sp, "sh", lambda *a, **k: rc)
    note = sp.generate(_args(), data)
    assert "3 episodes" in note and "12 transitions" in note
    assert "going on with them" in capsys.readouterr().out


def test_a_generate_that_committed_nothing_is_an_error(sp, monkeypatch, tmp_path):
    monkeypatch.setattr(sp, "sh", lambda *a, **k: -signal.SIGKILL)
    with pytest.raises(SystemExit, match="committed no episode"):
        sp.generate(_args(), tmp_path / "data")


def test_a_command_that_ignores_sigint_and_sigterm_is_killed_not_fatal(sp, monkeypatch):
    monkeypatch.setattr(sp, "STOP_WAIT_S", 1)
    stubborn = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); "
                "time.sleep(120)")
    t0 = time.monotonic()
    rc = sp.sh([sys.executable, "-c", stubborn], minutes=2 / 60, check=False)
    assert rc == -signal.SIGKILL and time.monotonic() - t0 < 40


def test_the_report_names_card_commit_data_and_minutes_per_stage(sp, tmp_path):
    data = _dataset(tmp_path / "data", 5)
    stages = sp.Stages(tmp_path, ["generate", "release"])
    stages.run("generate", lambda: "stopped: 5 episodes")
    stages.run("release", lambda: None)
    again = sp.Stages(tmp_path, ["generate"])  # a resumed call adds to the record
    again.run("generate", lambda: None)
    rec = json.loads((tmp_path / "stages.json").read_text())
    assert rec["generate"]["calls"] == 2 and rec["release"]["calls"] == 1
    info = sp.run_info(_args(), data, again)
    assert info["card"].startswith("cpu: ") and info["data"]["episodes"] == 5
    assert info["data"]["transitions"] == 20 and info["data"]["bytes"] > 0
    assert len(info["commit"].split()[0]) in (40, 7) or info["commit"].startswith("unknown")
    text = sp.run_section(info)
    for word in ("card: cpu", "code commit", "5 episodes, 20 transitions", "GB on disk",
                 "minutes per stage: generate", "release", "(2 calls)"):
        assert word in text, (word, text)


def test_unknown_stages_are_refused(sp, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["science_proof.py", "--stages", "generate,trian"])
    with pytest.raises(SystemExit) as e:
        sp.main()
    assert e.value.code == 2 and "trian" in capsys.readouterr().err


def test_trained_minutes_come_from_the_runs_last_metrics_line(sp, tmp_path):
    assert sp.trained_minutes(tmp_path / "none") == 0.0
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text('{"step": 1, "elapsed_s": 30}\n'
                                       '{"epoch": 1, "elapsed_s": 90}\n')
    assert sp.trained_minutes(run) == pytest.approx(1.5)


def _fake_train(calls: list[list[str]]):
    """An `sh` that records each command and, for `train`, leaves what the trainer leaves:
    last.pt and a metrics line with the minutes trained so far."""
    def sh(args, **_kw):
        calls.append(list(args))
        if "train" in args:
            out = Path(args[args.index("--out") + 1])
            out.mkdir(parents=True, exist_ok=True)
            before = 0.0
            if (out / "metrics.jsonl").exists():
                before = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])[
                    "elapsed_s"]
            minutes = float(args[args.index("--max-minutes") + 1])
            with (out / "metrics.jsonl").open("a") as f:
                f.write(json.dumps({"elapsed_s": before + 60 * minutes}) + "\n")
            (out / "last.pt").write_bytes(b"ckpt")
        return 0
    return sh


def test_a_fraction_trained_twice_goes_on_from_the_shorter_run(sp, monkeypatch, tmp_path):
    calls: list[list[str]] = []
    monkeypatch.setattr(sp, "sh", _fake_train(calls))
    monkeypatch.setattr(sys, "argv", ["science_proof.py", "--work", str(tmp_path), "--stages",
                                      "train", "--fractions", "1,1,0.1",
                                      "--train-minutes", "3.5,7,1"])
    sp.main()
    trains = [c for c in calls if "train" in c]
    outs = [Path(c[c.index("--out") + 1]).name for c in trains]
    assert outs == ["run-1-3.5min", "run-1-7min", "run-0.1"]
    minutes = [float(c[c.index("--max-minutes") + 1]) for c in trains]
    assert minutes == pytest.approx([3.5, 3.5, 1.0])  # the longer run trains only what it lacks
    assert "--resume" in trains[1] and "--resume" not in trains[0]
    assert sp.trained_minutes(tmp_path / "run-1-7min") == pytest.approx(7.0)
    calls.clear()
    sp.main()  # resumed with every run complete: nothing trains again
    assert not [c for c in calls if "train" in c]


def test_a_pair_named_twice_is_refused(sp, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["science_proof.py", "--stages", "train", "--fractions",
                                      "1,1", "--train-minutes", "2,2"])
    with pytest.raises(SystemExit) as e:
        sp.main()
    assert e.value.code == 2 and "pair once" in capsys.readouterr().err


def test_the_release_holds_out_a_validation_split_for_best_pt(sp, monkeypatch, tmp_path):
    data = _dataset(tmp_path / "data", 40)
    calls: list[list[str]] = []
    monkeypatch.setattr(sp, "sh", lambda args, **k: calls.append(list(args)) or 0)
    sp.release(argparse.Namespace(test_share=0.1, val_share=0.03), data, tmp_path / "rel")
    (cmd,) = calls
    assert float(cmd[cmd.index("--val-share") + 1]) == pytest.approx(0.2)  # 100 / 40, capped
    assert float(cmd[cmd.index("--test-share") + 1]) == pytest.approx(0.5)
