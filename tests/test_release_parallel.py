"""`release --jobs` writes the same bytes for any number of processes; a failing parallel
release leaves nothing behind; `verify` after a full verification of the same bytes reuses it
only while every byte is the same (and `--full` always runs everything)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from _release_helpers import write_sim_input

from dlo_data.errors import DatasetCorruptError
from dlo_data.release import verified
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.verify import folder_digests, verify_release

SMALL = 60_000  # target shard bytes: several shards per split


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sim_input(tmp_path_factory.mktemp("par") / "sim", 80, 5)


@pytest.fixture()
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("DLO_DATA_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "verified"


def _build(sim: Path, out: Path, jobs: int) -> None:
    build_release([sim], out, ReleaseOptions(figures=False, jobs=jobs, target_shard_bytes=SMALL))


def _without_times(path: Path) -> dict:
    doc = json.loads(path.read_text())
    doc.pop("created", None)
    doc.pop("updated", None)
    doc["source"]["release"]["provenance"].pop("created", None)
    return doc


def test_the_same_bytes_for_any_number_of_jobs(sim: Path, tmp_path: Path, cache: Path) -> None:
    one, two, three = tmp_path / "one", tmp_path / "two", tmp_path / "three"
    _build(sim, one, 1)
    _build(sim, two, 2)
    _build(sim, three, 3)
    files = sorted(p.relative_to(one).as_posix() for p in one.rglob("*") if p.is_file())
    assert len([f for f in files if f.startswith("data/")]) >= 4  # a parallel build indeed
    assert len([f for f in files if f.startswith("mcap/")]) >= 4
    for other in (two, three):
        assert sorted(p.relative_to(other).as_posix() for p in other.rglob("*")
                      if p.is_file()) == files
        for f in files:
            if f in ("manifest.json", "checksums.sha256", "README.md"):
                continue  # they carry the build time
            assert (one / f).read_bytes() == (other / f).read_bytes(), f
        assert _without_times(one / "manifest.json") == _without_times(other / "manifest.json")


def test_verify_after_release_reuses_the_full_check_until_a_byte_changes(
        sim: Path, tmp_path: Path, cache: Path) -> None:
    rel = tmp_path / "rel"
    _build(sim, rel, 2)
    assert len(list(cache.glob("*.json"))) == 1  # release verified it in full, recorded it
    again = verify_release(rel, jobs=2)
    assert again.ok and again.checked["reused"]["check_mcap"] is True
    assert again.checked["episodes"] == 80 and again.checked["files"] > 8
    assert "reused" in verify_release(rel, check_mcap=False).checked  # MCAP-checked covers it
    assert "reused" not in verify_release(rel, full=True).checked
    # a copy with the same bytes is the same release
    copy = tmp_path / "copy"
    shutil.copytree(rel, copy)
    assert "reused" in verify_release(copy).checked
    # one flipped byte anywhere: the deep checks run and find it
    m = json.loads((copy / "manifest.json").read_text())
    f = copy / m["shards"][1]["parquet"]["path"]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x04
    f.write_bytes(bytes(data))
    bad = verify_release(copy, jobs=2)
    assert not bad.ok and "reused" not in bad.checked
    assert any("sha256" in e for e in bad.errors) and any("CRC-32" in e for e in bad.errors)
    n = len(list(cache.glob("*.json")))
    assert not verify_release(copy).ok and len(list(cache.glob("*.json"))) == n  # not recorded
    # a checksum list rewritten to match the flipped byte: another key, checked in full
    (copy / "checksums.sha256").write_text("".join(
        f"{h}  {p}\n" for p, h in folder_digests(copy).items() if p != "checksums.sha256"))
    again = verify_release(copy)
    assert not again.ok and "reused" not in again.checked
    assert any("CRC-32" in e or "sha256 differs from the manifest" in e for e in again.errors)


def test_other_checking_code_never_reuses_a_record(sim: Path, tmp_path: Path, cache: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    rel = tmp_path / "rel"
    _build(sim, rel, 1)
    assert "reused" in verify_release(rel).checked
    monkeypatch.setattr(verified, "code_digest", lambda: "another version of the checks")
    assert "reused" not in verify_release(rel).checked


def test_a_forged_record_in_the_release_is_not_a_record(sim: Path, tmp_path: Path,
                                                        cache: Path) -> None:
    """Records live in the user's cache, keyed by content: nothing inside a release counts."""
    rel = tmp_path / "rel"
    _build(sim, rel, 1)
    for p in cache.glob("*.json"):
        shutil.copy(p, rel / "meta" / p.name)  # a release shipping "its" verification
        p.unlink()
    report = verify_release(rel)
    assert "reused" not in report.checked and not report.ok  # the extra file is reported
    assert any("not listed" in e for e in report.errors)


def test_a_failing_parallel_release_leaves_nothing(sim: Path, tmp_path: Path,
                                                   cache: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(sim, bad)
    m = json.loads((bad / "manifest.json").read_text())
    f = bad / m["shards"][0]["parquet"]["path"]
    data = bytearray(f.read_bytes())
    data[len(data) // 3] ^= 0x01
    f.write_bytes(bytes(data))
    out = tmp_path / "out" / "REL"
    with pytest.raises(DatasetCorruptError, match="sha256 differs") as info:
        build_release([bad], out, ReleaseOptions(figures=False, jobs=2))
    assert info.value.file == str(f)  # the worker's error keeps its fields
    assert not (tmp_path / "out").exists()  # not even the parent it made
    r = subprocess.run([sys.executable, "-m", "dlo_data.cli", "release", str(bad), "--out",
                        str(out), "--no-figures", "--jobs", "2"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "sha256 differs" in r.stderr
    assert not (tmp_path / "out").exists()  # not even the parent it made


def test_an_index_that_names_other_rows_is_refused(sim: Path, tmp_path: Path,
                                                   cache: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(sim, bad)
    doc = json.loads((bad / "manifest.json").read_text())
    doc["episodes"]["row"][3] += 1  # episode 3 now "starts" one row into itself
    (bad / "manifest.json").write_text(json.dumps(doc))
    out = tmp_path / "out" / "REL"
    with pytest.raises(DatasetCorruptError, match="hold another episode"):
        build_release([bad], out, ReleaseOptions(figures=False, jobs=2))
    assert not (tmp_path / "out").exists()  # not even the parent it made


def test_verify_cli_says_when_it_reuses_and_full_runs_everything(
        sim: Path, tmp_path: Path, cache: Path) -> None:
    rel = tmp_path / "rel"
    _build(sim, rel, 1)
    env = dict(os.environ, DLO_DATA_CACHE=str(cache.parent))
    r = subprocess.run([sys.executable, "-m", "dlo_data.cli", "verify", str(rel)],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "verified in full at" in r.stdout and ": OK (" in r.stdout
    r = subprocess.run([sys.executable, "-m", "dlo_data.cli", "verify", str(rel), "--full",
                        "--jobs", "2"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "verified in full at" not in r.stdout and ": OK (" in r.stdout
