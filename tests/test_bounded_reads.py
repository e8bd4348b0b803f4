"""Hostile manifests and side files (issue 33, items 4 and 6): one error line, never a
traceback, never data read as good.

A 100,000-deep nested manifest, a manifest nested past the depth bound, an oversized one,
malformed `stats` blocks, an empty one, an episode dropped from the index, non-UTF-8 release
files, footer flips in a shard whose manifest has no footer CRC-32, and old shards without read
checksums (a warning on open).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import pytest
from _release_helpers import write_sim_input

from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DatasetCorruptError, DloDataError
from dlo_data.info import dataset_info
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.verify import verify_release
from dlo_data.store import jsonread
from dlo_data.store.reader import UncheckedShardsWarning
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

REPO = Path(__file__).resolve().parents[1]
OLD_NEWTON_SHORT = Path(__file__).parent / "data" / "old_newton_short"  # before checksums


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("clean") / "ds"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(6):
            w.add(random_episode(e, t=4, seed=2))
            if e % 3 == 2:
                w.commit()
    return root


def _copy(clean: Path, tmp_path: Path, name: str) -> Path:
    root = tmp_path / name
    shutil.copytree(clean, root)
    return root


def _edit(root: Path, edit: Callable[[dict], None]) -> Path:
    doc = json.loads((root / "manifest.json").read_text())
    edit(doc)
    (root / "manifest.json").write_text(json.dumps(doc))
    return root


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "dlo_data.cli", *args], capture_output=True,
                          text=True, env=env, timeout=120)


def _every_reader_says_one_line(root: Path, words: str) -> None:
    report = validate_dataset(root)
    assert [v.rule for v in report.violations] == ["manifest"]
    assert words in report.violations[0].message, report.violations[0].message
    for call in (lambda: open_dataset(root), lambda: dataset_info(root),
                 lambda: DatasetWriter(root, resume=True)):
        with pytest.raises(DatasetCorruptError, match=words):
            call()
    for cmd in ("validate", "info"):
        res = _cli(cmd, str(root))
        out = res.stdout + res.stderr
        assert res.returncode in (1, 2) and "Traceback" not in out and words in out, out[-2000:]


def test_a_100000_deep_manifest_is_one_line_not_a_recursion_error(clean: Path,
                                                                  tmp_path: Path) -> None:
    root = _copy(clean, tmp_path, "deep")
    (root / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    _every_reader_says_one_line(root, "nested too deeply")


def test_nesting_past_the_bound_inside_a_valid_manifest_is_refused(clean: Path,
                                                                   tmp_path: Path) -> None:
    """200 levels parse, but json.dumps on a resumed writer's save (and any walk) would recurse
    through them: refused at read."""
    deep: object = 1
    for _ in range(200):
        deep = {"x": deep}
    root = _edit(_copy(clean, tmp_path, "meta"), lambda d: d["episode_meta"].update(
        {"0": deep}))
    _every_reader_says_one_line(root, "nested more than 64 levels")


def test_an_oversized_manifest_is_refused_before_it_is_read(clean: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    root = _copy(clean, tmp_path, "big")
    monkeypatch.setattr(jsonread, "MANIFEST_MAX_BYTES", 1000)
    with pytest.raises(DatasetCorruptError, match="more than the 1,000 B"):
        open_dataset(root)


MALFORMED_STATS = {
    "fields not an object": {"episodes": 6, "transitions": 24, "fields": "abc"},
    "field without keys": {"episodes": 6, "transitions": 24, "action_split": {},
                           "grasp_index_hist": [], "fields": {"state": {}}},
    "no fields": {"episodes": 6},
    "histogram garbage": "hist",
    "wrong dims": "dims",
    "not an object": [1, 2],
}


def _malformed(doc: dict, name: str) -> None:
    value = MALFORMED_STATS[name]
    if value == "hist":
        doc["stats"]["fields"]["state"]["_hist"] = {"shape": [3, 1024], "zlib_b64": "!!"}
    elif value == "dims":
        doc["stats"]["fields"]["delta"]["mean"] = [0.0, 0.0, 0.0, 0.0]
    else:
        doc["stats"] = value


@pytest.mark.parametrize("name", list(MALFORMED_STATS))
def test_a_malformed_stats_block_never_crashes_info_or_a_resumed_writer(
        clean: Path, tmp_path: Path, name: str) -> None:
    root = _edit(_copy(clean, tmp_path, "s"), lambda d: _malformed(d, name))
    if name == "not an object":  # the manifest's structure check catches this one first
        with pytest.raises(DatasetCorruptError, match="stats"):
            dataset_info(root)
        return
    info = dataset_info(root)
    assert any("malformed stats block" in p for p in info["file_problems"]), info
    assert any(v.rule == "manifest_stats" for v in validate_dataset(root).errors)
    res = _cli("info", str(root))
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    # a resumed writer rebuilds the block from the shards (and says so in the events)
    with DatasetWriter(root, resume=True) as w:
        w.add(random_episode(6, t=4, seed=2))
    report = validate_dataset(root)
    assert report.ok, report.errors
    events = json.loads((root / "manifest.json").read_text())["events"]
    assert events["stats_rebuilt"]["count"] == 1


def test_an_empty_stats_block_fails_validate(clean: Path, tmp_path: Path) -> None:
    root = _edit(_copy(clean, tmp_path, "empty"), lambda d: d.update(stats={}))
    errors = validate_dataset(root).errors
    assert [v.rule for v in errors] == ["manifest_stats"] and "empty" in errors[0].message


def test_an_episode_dropped_from_the_index_is_refused_at_open(clean: Path,
                                                              tmp_path: Path) -> None:
    """It used to open as 5 of 6 episodes; the footer's row count now disagrees at open."""
    def drop(d: dict) -> None:
        for col in d["episodes"].values():
            del col[1]

    root = _edit(_copy(clean, tmp_path, "drop"), drop)
    with pytest.raises(DatasetCorruptError, match="episode index places 10 rows in this shard, "
                                                  "which holds 15"):
        open_dataset(root)
    assert any(v.rule == "episode_index" for v in validate_dataset(root).errors)


def test_old_shards_without_checksums_warn_on_open(clean: Path) -> None:
    with pytest.warns(UncheckedShardsWarning, match="no read checksums"):
        open_dataset(OLD_NEWTON_SHORT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        open_dataset(clean)  # shards with checksums: no warning
        open_dataset(OLD_NEWTON_SHORT, verify="full")  # hashed in full at open: no warning
    info = dataset_info(OLD_NEWTON_SHORT)
    assert info["file_problems"] == []  # a warning, not a problem


def test_footer_flips_without_a_footer_crc_in_the_manifest_are_errors(
        clean: Path, tmp_path: Path) -> None:
    """Every 4th byte of the footer flipped, the manifest's footer_crc32 removed: each open
    and read is a DloDataError or good data, never another exception (UnicodeDecodeError,
    AttributeError of a column type changed by the flip)."""
    def strip(d: dict) -> None:
        for s in d["shards"]:
            s.pop("footer_crc32", None)

    root = _edit(_copy(clean, tmp_path, "foot"), strip)
    shard = root / "data" / "shard-00000.parquet"
    data = shard.read_bytes()
    n = int.from_bytes(data[-8:-4], "little")
    errors = 0
    for k in range(len(data) - 8 - n, len(data) - 8, 4):
        flipped = bytearray(data)
        flipped[k] ^= 0xFF
        shard.write_bytes(bytes(flipped))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UncheckedShardsWarning)
            try:
                ds = open_dataset(root)
                for e in ds.episode_ids[:3]:
                    ds.episode(int(e))
            except DloDataError:
                errors += 1
    assert errors > n // 8  # most flips are caught (the rest hit bytes nobody reads)


def test_verify_names_non_utf8_release_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                             ) -> None:
    monkeypatch.setenv("DLO_DATA_CACHE", str(tmp_path / "cache"))
    sim = write_sim_input(tmp_path / "sim", 6, 3)
    rel = tmp_path / "REL"
    build_release([sim], rel, ReleaseOptions(figures=False, jobs=1))
    for name, words in (("README.md", "README.md: not UTF-8"),
                        ("meta/stats.json", "statistics file is not UTF-8"),
                        ("checksums.sha256", "checksums.sha256: not UTF-8")):
        copy = tmp_path / name.replace("/", "_")
        shutil.copytree(rel, copy)
        (copy / name).write_bytes(b"\xff\xfe" + (copy / name).read_bytes())
        report = verify_release(copy, full=True)
        assert not report.ok and any(words in e for e in report.errors), report.errors
        res = _cli("verify", str(copy))
        assert res.returncode == 1 and "Traceback" not in res.stdout + res.stderr
        assert words in res.stdout, res.stdout
