"""The first hour of a new user (issue 36): what they type wrong, and what they must be told.

Each case is a command line a new user tried: a URL where only a folder works, an output folder
full of their own files, a negative seed, a command whose optional extra is not installed, a
look at a damaged dataset. Every one ends in one line naming the argument or file and what is
wrong (exit 2), or in a result that says what it did not check; never a traceback, never an exit
0 on a wrong result, never something left on disk.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dlo_data import DatasetWriter
from dlo_data.synthetic import random_episode

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "samples"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["COLUMNS"] = "200"
    return env


def _run(*args: str, cwd: Path | None = None, missing: tuple[str, ...] = ()
         ) -> subprocess.CompletedProcess:
    """The CLI; `missing` modules behave as if not installed (import of them fails)."""
    code = textwrap.dedent(f"""
        import sys
        for m in {list(missing)!r}:
            sys.modules[m] = None
        sys.argv = ["dlo-data", *sys.argv[1:]]
        from dlo_data.cli import main
        main()
    """)
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd, env=_env())


def _one_line_error(res: subprocess.CompletedProcess, code: int = 2) -> str:
    assert res.returncode == code, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    return lines[0]


@pytest.fixture()
def small(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(6):
            w.add(random_episode(e, t=6, seed=3))
    return root


# -- 1. a URL without --ray ------------------------------------------------------------------
def test_generate_refuses_a_url_without_ray(tmp_path):
    line = _one_line_error(_run("generate", "--out", "s3://bucket/x", cwd=tmp_path))
    assert "s3://bucket/x" in line and "--ray" in line
    assert list(tmp_path.iterdir()) == []  # no ./s3:/bucket/x


def test_ingest_refuses_a_url(tmp_path):
    line = _one_line_error(_run("ingest", str(SAMPLES / "tuples"), "--format", "tuples",
                                "--out", "s3://bucket/x", cwd=tmp_path))
    assert "s3://bucket/x" in line and "local folder" in line
    assert list(tmp_path.iterdir()) == []


# -- 2. an existing folder that is not a dataset ---------------------------------------------
@pytest.mark.parametrize("command", ["generate", "ingest"])
def test_a_folder_of_user_files_is_refused(command, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("my notes")
    args = (["generate", "--out", str(mine)] if command == "generate" else
            ["ingest", str(SAMPLES / "tuples"), "--format", "tuples", "--out", str(mine)])
    line = _one_line_error(_run(*args))
    assert str(mine) in line and "not a dataset" in line and "notes.txt" in line
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    if command == "ingest":  # an empty folder, or what a crashed writer left, is fine
        (mine / "notes.txt").unlink()
        (mine / "data").mkdir()
        (mine / ".writer.lock").write_text("")
        res = _run(*args, "--no-progress")
        assert res.returncode == 0, res.stderr
        assert (mine / "manifest.json").is_file()


def test_an_existing_dataset_is_refused_at_once_naming_resume(small):
    res = _run("generate", "--out", str(small))
    line = _one_line_error(res)
    assert "a dataset already exists here" in line and "--resume" in line
    assert "pass resume" not in line


# -- 3. argument ranges before any work --------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["generate", "--seed", "-1", "--episodes", "1"], "--seed must be >= 0"),
    (["generate", "--commit-every", "-5"], "--commit-every must be >= 0"),
    (["generate", "--commit-every", "nan"], "--commit-every must be >= 0"),  # ran, exit 0
    (["generate", "--episodes", "99999999999999999999"], "--episodes must be at most"),  # OOM
    (["generate", "--max-minutes", "0"], "--max-minutes must be > 0"),
    (["generate", "--max-minutes", "nan"], "--max-minutes must be > 0"),
    (["train", "DATA", "--lr", "0"], "--lr must be > 0"),
    (["train", "DATA", "--device", "gpu"], "--device must be cpu, cuda or cuda:N"),
    (["train", "DATA", "--max-minutes", "-1"], "--max-minutes must be > 0"),
])
def test_bad_ranges_are_one_line_and_write_nothing(args, message, tmp_path):
    args = [str(tmp_path / "DATA") if a == "DATA" else a for a in args]
    res = _run(*args, "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert message in _one_line_error(res)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args", [
    ["validate", "DS", "--jobs", "0"],
    ["release", "DS", "--out", "REL", "--jobs", "0"],
    ["verify", "DS", "--jobs", "0"],
    ["train", "DS", "--out", "REL", "--epochs", "0"],
    ["train", "DS", "--out", "REL", "--batch-size", "0"],
    ["train", "DS", "--out", "REL", "--seed", "-3"],
    ["eval", "DS", "DS", "--horizon", "0"],
])
def test_counts_below_their_range_are_usage_errors(args, small, tmp_path):
    args = [str(small) if a == "DS" else str(tmp_path / "rel") if a == "REL" else a
            for a in args]
    res = _run(*args)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert [x for x in res.stderr.splitlines() if x.startswith("error: Invalid value for")]
    assert not (tmp_path / "rel").exists()


# -- 4, 5. a missing optional extra: one line naming it, exit 2, every command ------------------
MISSING = [
    (["train", "DS", "--out", "RUN"], ("torch",), ".[torch]"),
    (["eval", "RUN", "DS"], ("torch",), ".[torch]"),
    (["eval", "RUN", "DS"], ("matplotlib",), ".[plot]"),
    (["view", "DS", "--episode", "0", "--out", "OUT/e.png"], ("matplotlib",), ".[plot]"),
    (["plot", "DS", "--out", "OUT"], ("matplotlib",), ".[plot]"),
    (["release", "DS", "--out", "OUT"], ("matplotlib",), ".[plot]"),
    (["release", "DS", "--out", "OUT", "--no-figures"], ("yaml",), ".[hf]"),  # built, then
    (["release", "DS", "--out", "OUT"], ("yaml",), ".[hf]"),  # refused by its own verify
    (["serve", "DS"], ("uvicorn",), ".[serve]"),
    (["generate", "--out", "OUT"], ("newton",), ".[sim]"),
    (["generate", "--out", "OUT", "--ray", "local"], ("ray",), ".[ray]"),
    (["verify", "DS", "--resimulate", "1"], ("warp",), ".[sim]"),
    (["ingest", "RGBD", "--format", "rgbd", "--out", "OUT"], ("PIL",), ".[vision]"),
    (["ingest", "RGBD", "--out", "OUT"], ("PIL",), ".[vision]"),
]


@pytest.mark.parametrize("args, missing, extra", MISSING,
                         ids=[f"{a[0]}-{m[0]}" for a, m, _ in MISSING])
def test_a_missing_extra_is_one_line_naming_it(args, missing, extra, small, tmp_path):
    args = [{"DS": str(small), "RUN": str(tmp_path / "run"), "RGBD": str(SAMPLES / "rgbd")}.get(
        a, a.replace("OUT", str(tmp_path / "out"))) for a in args]
    line = _one_line_error(_run(*args, missing=missing))
    assert f'pip install -e "{extra}"' in line and missing[0] in line, line
    assert not (tmp_path / "out").exists() and not (tmp_path / "run").exists()


def test_an_import_error_of_an_optional_module_deep_inside_is_the_same_one_line(small):
    """The net under every command: an extra a command forgot to ask for (here: torch, deep in
    the model code) still ends in the one line, not a traceback."""
    from dlo_data.commands.extras import from_import_error

    err = from_import_error("stats", ModuleNotFoundError("no torch", name="torch.nn"))
    assert err is not None and err.exit_code == 2 and '".[torch]"' in str(err)
    assert from_import_error("stats", ModuleNotFoundError("x", name="dlo_data.nope")) is None


def test_the_readme_table_says_which_extra_each_command_needs():
    from dlo_data.commands.extras import COMMAND_EXTRAS

    text = (REPO / "README.md").read_text()
    head = next(line for line in text.splitlines() if line.startswith("| command |"))
    assert "needs extra" in head
    rows = [line for line in text.splitlines() if line.startswith("| `dlo-data ")]
    said: dict[str, str] = {}
    for row in rows:
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", row.strip("|"))]
        assert len(cells) == 3, row
        for name in re.findall(r"`dlo-data ([a-z]+)", cells[0]):
            said[name] = cells[2]
    assert said == COMMAND_EXTRAS


# -- 8. long work on a slow device says how long before it is under way ------------------------
def test_a_forwarddlo_run_on_a_cpu_says_it_takes_weeks():
    from dlo_data.sim.generate import long_run_note
    from dlo_data.sim.recipe import load_recipe

    r = load_recipe("forwarddlo")
    note = long_run_note(r, r.episodes, 8, "cpu", frames_per_s=5.0)
    assert note is not None and "days" in note and "43,200 episodes" in note
    assert "--device cuda:0" in note and "--resume" in note
    assert long_run_note(load_recipe("quick"), 2, 2, "cpu", frames_per_s=5.0) is None


# -- 9. info and stats say what they did not check ---------------------------------------------
def test_info_and_stats_say_they_answer_from_the_manifest(small):
    shard = next((small / "data").glob("*.parquet"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0xFF  # content damaged, size and footer intact
    shard.write_bytes(bytes(data))
    for command in ("info", "stats"):
        res = _run(command, str(small))
        assert res.returncode == 0, res.stderr
        assert "answered from the manifest" in res.stdout
        assert f"dlo-data validate {small}" in res.stdout
        doc = json.loads(_run(command, str(small), "--json").stdout)
        assert "dlo-data validate" in doc["answered_from"]
    assert _run("validate", str(small)).returncode == 1


# -- 10. the smaller ones ------------------------------------------------------------------------
def test_help_shows_flags_without_a_value_type():
    for command, flag in (("info", "--json"), ("generate", "--resume"), ("ingest", "--strict"),
                          ("release", "--overwrite")):
        shown = _run(command, "--help").stdout
        assert flag in shown and "<bool>" not in shown, command
    for command in ("serve", "release"):  # several folders: no Python annotation shown
        shown = _run(command, "--help").stdout
        assert "<path...>" in shown and "list[" not in shown, command


@pytest.mark.parametrize("what", ["file", "empty", "foreign"])
def test_validate_on_something_that_is_not_a_dataset_is_a_usage_error(what, tmp_path):
    p = tmp_path / what
    if what == "file":
        p.write_text("x")
    else:
        p.mkdir()
        if what == "foreign":
            (p / "photo.jpg").write_bytes(b"x")
    line = _one_line_error(_run("validate", str(p)))
    assert str(p) in line and ("is a file" in line if what == "file" else
                               "no manifest.json" in line)


def test_the_trainer_says_whole_episodes_not_windows_of_0():
    from dlo_data.commands.train import windows_text

    assert windows_text(1565, 200, 0) == ("1,565 train / 200 validation episodes, each one "
                                          "whole window (--window 0)")
    assert windows_text(10, 2, 5) == "10 train / 2 validation windows of 5 transitions"


def test_the_readme_snippet_shows_data_on_the_readme_quick_dataset(tmp_path, capsys):
    """The snippet runs on a dataset shaped like the README's own `out/quick` (2 episodes of 3
    transitions) and each loop shows something (`ds.windows(10)` used to yield nothing)."""
    text = (REPO / "README.md").read_text()
    code = next(block for block in re.findall(r"```python\n(.*?)```", text, re.S)
                if 'open_dataset("out/quick")' in block)
    root = tmp_path / "quick"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(2):
            w.add(random_episode(e, t=3, seed=4))
    exec(code.replace('"out/quick"', repr(str(root))), {})
    shown = capsys.readouterr().out.splitlines()
    assert "0 (3, 70, 3) (3, 70, 3)" in shown and "0 (2, 3, 70, 3)" in shown
    assert len(shown) == 4


@pytest.mark.parametrize("command", ["release", "export"])
def test_a_folder_of_user_files_is_refused_without_suggesting_overwrite(command, small,
                                                                         tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "a.txt").write_text("mine")
    extra = ["--no-figures", "--no-mcap"] if command == "release" else []
    for more in ([], ["--overwrite"]):
        line = _one_line_error(_run(command, str(small), "--out", str(mine), *extra, *more))
        assert "a.txt" in line and "--overwrite" not in line, line
    assert [p.name for p in mine.iterdir()] == ["a.txt"]


def test_a_live_writer_is_named_at_once_not_after_newton_loads(small):
    import time

    holder = DatasetWriter(small, resume=True)  # this process holds the folder's lock
    try:
        t0 = time.monotonic()
        line = _one_line_error(_run("generate", "--out", str(small), "--resume"))
        took = time.monotonic() - t0
    finally:
        holder.close()
    assert "another writer is using this dataset folder" in line and "pid" in line
    assert took < 4.0, f"{took:.1f} s"  # Newton and Warp took 5-12 s to load before the check


# -- found on the fresh-clone probe of 2026-12-22 ---------------------------------------------
def test_verify_on_a_plain_dataset_names_validate_not_two_release_errors(small):
    line = _one_line_error(_run("verify", str(small)))
    assert "a dataset, not a release" in line and f"dlo-data validate {small}" in line
    assert "dlo-data release" in line


# -- found on the fresh-clone probe of 2026-12-22, second pass --------------------------------
def test_dlo_data_alone_shows_the_help_without_an_empty_error_line():
    res = _run()
    assert "Usage" in res.stdout + res.stderr and "generate" in res.stdout + res.stderr
    assert "error:" not in res.stderr and "Traceback" not in res.stderr
    assert res.returncode == 2  # click's convention for "no command given"


@pytest.mark.parametrize("args", [
    ["info", "s3://bucket/x"],
    ["validate", "https://example.org/d"],
    ["stats", "gs://b/d"],
    ["verify", "s3://bucket/rel"],
    ["release", "DS", "--out=s3://bucket/rel", "--no-figures"],
    ["export", "DS", "--out", "file:///tmp/x"],
])
def test_a_url_to_a_local_folder_command_is_named_as_a_url_not_mangled(args, small, tmp_path):
    """typer's Path turned `s3://bucket/x` into `s3:/bucket/x`, which "does not exist"."""
    args = [str(small) if a == "DS" else a for a in args]
    url = next(a.split("=", 1)[-1] for a in args if "://" in a)
    line = _one_line_error(_run(*args, cwd=tmp_path))
    assert line.startswith(f"error: {url}: dlo-data {args[0]} works on local folders"), line
    assert "open_dataset" in line
    assert not [p for p in tmp_path.rglob("*") if ":" in p.name]  # no ./s3: folder


@pytest.mark.parametrize("what", ["missing", "file", "empty"])
def test_verify_on_no_folder_is_a_usage_error_on_stderr(what, tmp_path):
    """It printed `error: ...` on stdout plus a FAILED line, exit 1, as if a release failed."""
    p = tmp_path / what
    if what == "file":
        p.write_text("x")
    elif what == "empty":
        p.mkdir()
    line = _one_line_error(_run("verify", str(p)))
    assert str(p) in line and {"file": "is a file", "missing": "does not exist",
                               "empty": "not a release folder"}[what] in line


def test_generate_on_cuda_without_a_driver_is_one_line_before_warp_loads(tmp_path, monkeypatch):
    import ctypes

    from dlo_data.commands import generate as cmd
    from dlo_data.errors import DloDataError

    def no_driver(name, *a, **k):
        raise OSError(f"{name}: cannot open shared object file")

    monkeypatch.setattr(ctypes, "CDLL", no_driver)
    monkeypatch.setattr(cmd.sys, "platform", "linux")
    with pytest.raises(DloDataError, match=r"--device cuda:0: this machine has no CUDA driver"):
        cmd.check_cuda_driver("cuda:0")
    cmd.check_cuda_driver("cpu")  # not asked for CUDA: nothing is loaded


def test_verify_of_a_release_without_pyyaml_is_one_line(tmp_path):
    """The card check read the YAML front matter with pyyaml: a deep ModuleNotFoundError."""
    (tmp_path / "rel").mkdir()
    (tmp_path / "rel" / "checksums.sha256").write_text("")
    line = _one_line_error(_run("verify", str(tmp_path / "rel"), missing=("yaml",)))
    assert "dlo-data verify" in line and "yaml" in line and 'pip install -e ".[hf]"' in line


def test_a_resume_with_fewer_episodes_than_committed_is_refused(small):
    """It exited 0 saying "1 already committed" while the dataset kept all 6 episodes."""
    line = _one_line_error(_run("generate", "--out", str(small), "--resume", "--episodes", "2"))
    assert "--episodes 2" in line and "4 episode(s) with ids >= 2" in line
