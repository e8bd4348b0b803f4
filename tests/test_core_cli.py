"""The CLI as a user meets it: info, validate (text and --json), clear errors, light imports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dlo_data import DatasetWriter
from dlo_data.synthetic import random_episode


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dlo_data.cli", *args], capture_output=True,
                          text=True, timeout=120)


@pytest.fixture()
def small(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(5):
            w.add(random_episode(e, t=8, seed=2))
    return root


def test_info_prints_summary(small):
    out = _run("info", str(small))
    assert out.returncode == 0, out.stderr
    assert "episodes       5" in out.stdout and "transitions 40" in out.stdout
    assert "action split" in out.stdout and "mm" in out.stdout
    assert "schema         1.0" in out.stdout
    data = json.loads(_run("info", str(small), "--json").stdout)
    assert data["episodes"] == 5 and data["transitions"] == 40
    assert sum(v["count"] for v in data["action_split"].values()) == 40


def test_validate_ok_and_json(small):
    out = _run("validate", str(small))
    assert out.returncode == 0 and "OK" in out.stdout
    (small / "stray.bin").write_bytes(b"x")
    out = _run("validate", str(small), "--json")
    assert out.returncode == 1
    rep = json.loads(out.stdout)
    assert rep["ok"] is False and rep["violations"][0]["file"] == "stray.bin"


@pytest.mark.parametrize("command", ["info", "validate", "stats"])
def test_bad_path_is_a_clear_error_not_a_traceback(command, tmp_path):
    out = _run(command, str(tmp_path / "nowhere"))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and "nowhere" in out.stderr


def test_import_is_light():
    code = ("import sys, dlo_data; from dlo_data import open_dataset; "
            "bad = [m for m in ('warp', 'newton', 'cv2', 'torch', 'transformers') "
            "if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_reading_shards_imports_no_heavy_modules(small):
    code = (f"import sys; from dlo_data import open_dataset; ds = open_dataset({str(small)!r}); "
            "ds.episode(0); list(ds.windows(3)); "
            "print([m for m in ('warp', 'newton', 'cv2') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_resources_found():
    from dlo_data.resources import resource_dir

    assert (resource_dir("schemas") / "transition-v1.json").exists()


@pytest.mark.parametrize("args", [
    ["nosuch"],
    ["info"],
    ["generate", "--out", "x", "--episodes", "abc"],
    ["generate", "--out", "x", "--solver-path", "banana"],
    ["view", "somewhere"],
])
def test_usage_errors_are_short_and_exit_2(args, tmp_path):
    out = subprocess.run([sys.executable, "-m", "dlo_data.cli", *args], capture_output=True,
                         text=True, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    (line,) = out.stderr.splitlines()  # one line: the message and where the options are
    assert line.startswith("error: ") and "--help` lists the options" in line
    assert not (tmp_path / "x").exists()


# (command line, option, its choices): choices typed as Literal, so typer lists and checks them
CHOICES = [
    (["generate", "--out", "x"], "--solver-path", ["newton", "fused"]),
    (["ingest", "src", "--out", "x"], "--format",
     ["auto", "tuples", "rgbd", "aloha-hdf5", "lerobot", "rosbag", "states"]),
    (["ingest", "src", "--out", "x"], "--units", ["m", "cm", "mm"]),
    (["ingest", "src", "--out", "x"], "--source", ["real", "sim"]),
    (["release", "a", "--out", "x"], "--group-real-by", ["run", "episode"]),
    (["export", "a", "--out", "x"], "--format", ["lerobot"]),
    (["train", "a", "--out", "x"], "--layout", ["table2", "loaders"]),
    (["eval", "run", "a"], "--checkpoint", ["best", "last"]),
    (["eval", "run", "a"], "--episodes", ["auto", "val", "test", "all"]),
    (["serve", "a"], "--log-level", ["critical", "error", "warning", "info", "debug", "trace"]),
]


@pytest.mark.parametrize("args, option, choices", CHOICES, ids=lambda v: str(v)[:20])
def test_choices_are_listed_in_help_and_a_wrong_one_is_one_clear_line(args, option, choices,
                                                                      tmp_path):
    import os

    env = {**os.environ, "COLUMNS": "200"}
    shown = subprocess.run([sys.executable, "-m", "dlo_data.cli", args[0], "--help"],
                           capture_output=True, text=True, env=env, timeout=120).stdout
    assert "<" + "|".join(choices) + ">" in shown, shown
    out = subprocess.run([sys.executable, "-m", "dlo_data.cli", *args, option, "banana"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    errors = out.stderr.splitlines()
    assert len(errors) == 1 and errors[0].startswith("error: ") and f"'{option}'" in errors[0]
    assert "'banana' is not one of " + ", ".join(f"'{c}'" for c in choices) in errors[0]
    assert not (tmp_path / "x").exists()


def test_cli_choices_agree_with_the_library():
    """The choices are spelled out in the command modules (so --help imports nothing heavy);
    they must be the library's own lists."""
    from typing import get_args

    from dlo_data.commands import generate, ingest
    from dlo_data.ingest.formats import FORMATS
    from dlo_data.ingest.rope_profile import MEASURED_BY, SOURCES, UNITS
    from dlo_data.sim.recipe import SOLVER_PATHS

    assert get_args(generate.SolverPath) == SOLVER_PATHS
    assert get_args(ingest.Format) == ("auto", *FORMATS)
    assert get_args(ingest.Units) == tuple(UNITS)
    assert get_args(ingest.SourceKind) == SOURCES
    assert get_args(ingest.MeasuredBy) == MEASURED_BY


def test_cli_choices_of_the_extras_agree_with_their_libraries():
    """serve's log levels are uvicorn's, train's layouts the model config's (extras the core
    on Python 3.10 does not install: skipped there, run on the main Python)."""
    from typing import get_args, get_type_hints

    uvicorn_config = pytest.importorskip("uvicorn.config")
    pytest.importorskip("torch")
    from dlo_data.commands import serve, train
    from dlo_data.models.forwarddlo import ForwardDLOConfig

    assert get_args(serve.LogLevel) == tuple(uvicorn_config.LOG_LEVELS)
    assert get_args(train.Layout) == get_args(get_type_hints(ForwardDLOConfig)["layout"])


def test_version_prints_the_package_version():
    out = _run("--version")
    assert out.returncode == 0
    assert out.stdout.startswith("dlo-data ")


@pytest.mark.parametrize("args, message", [
    (["--worlds", "-1"], "--worlds must be >= 1"),
    (["--worlds", "0"], "--worlds must be >= 1"),
    (["--device", "banana"], "--device must be cpu, cuda or cuda:N"),
    (["--episodes", "0"], "--episodes must be >= 1"),
])
def test_bad_generate_arguments_are_refused_before_anything_is_written(args, message, tmp_path):
    out = subprocess.run([sys.executable, "-m", "dlo_data.cli", "generate", "--out",
                          str(tmp_path / "d"), *args], capture_output=True, text=True)
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("sub", ["", "sub"])
def test_generate_out_under_a_file_is_refused(sub, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    target = f / sub if sub else f
    out = _run("generate", "--out", str(target))
    assert out.returncode == 2
    assert "is a file, not a folder" in out.stderr
    assert f.read_text() == "x"


def test_release_out_under_a_file_is_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    # --no-figures: the check needs no plot extra (the core-only 3.10 install has none)
    out = _run("release", str(tmp_path), "--out", str(f / "rel"), "--no-figures")
    assert out.returncode == 2 and "is a file, not a folder" in out.stderr
    assert "Traceback" not in out.stderr


def test_info_checks_the_files_cheaply_and_names_a_truncated_shard(small):
    assert "end markers match the manifest" in _run("info", str(small)).stdout
    shard = next((small / "data").glob("*.parquet"))
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    out = _run("info", str(small))
    assert out.returncode == 1
    assert f"data/{shard.name}" in out.stdout and "the manifest says" in out.stdout
    rep = json.loads(_run("info", str(small), "--json").stdout)
    assert len(rep["file_problems"]) == 1


def test_stats_warns_when_a_shard_no_longer_matches_the_manifest(small):
    assert _run("stats", str(small)).returncode == 0
    shard = next((small / "data").glob("*.parquet"))
    shard.write_bytes(shard.read_bytes()[:-10])
    out = _run("stats", str(small))
    assert out.returncode == 1 and "shard file problem" in out.stderr
