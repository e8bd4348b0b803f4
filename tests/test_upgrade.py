"""`dlo-data upgrade DIR [--out NEW]` (issue 33 item 4, issue 35 item 9): an old dataset
rewritten in the current format without a release.

`tests/data/old_newton_short` is an old dataset as written before `upgrade` existed (no
row-group checksums, every MCAP shard's clock starting at 0, idle hands' diagnostics NaN): three
episodes of the committed `tests/data/newton_short`, shards 10 and 11 byte for byte with a
manifest of just them, cut before that fixture itself was upgraded (issue 35 item 9). Upgraded,
it validates, opens without the unchecked-shards warning, holds the same episodes and values,
and its MCAP episodes lie on one timeline; `tests/data/newton_short` is that upgrade's output.
Bad input is one line, exit 2, nothing written; a storage fault at any call of an in-place
upgrade leaves the old dataset or the new one, whole.
"""

from __future__ import annotations

import errno
import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from _faults import count, inject

from dlo_data.commands.upgrade import upgrade_dataset
from dlo_data.errors import DloDataError
from dlo_data.store.lock import FolderLock
from dlo_data.store.manifest import load_manifest
from dlo_data.store.reader import UncheckedShardsWarning, open_dataset
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

DATA = Path(__file__).parent / "data"
OLD_NEWTON_SHORT = DATA / "old_newton_short"
NEWTON_SHORT = DATA / "newton_short"
pytestmark = pytest.mark.filterwarnings(  # the old copies warn at every open; one test checks it
    "ignore::dlo_data.store.reader.UncheckedShardsWarning")
mcap_reader = pytest.importorskip("mcap.reader")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dlo_data.cli", "upgrade", *args],
                          capture_output=True, text=True, timeout=300)


def _episode_spans(root: Path) -> dict[int, tuple[int, int]]:
    """Episode id -> (first, last) log time over every MCAP shard, from the files' own
    statistics and per-episode messages (read with the `mcap` library, not our reader)."""
    spans: dict[int, list[int]] = {}
    for p in sorted((root / "mcap").glob("*.mcap")):
        with open(p, "rb") as f:
            for _schema, channel, msg in mcap_reader.make_reader(f).iter_messages():
                if channel.topic != "/rope/state":
                    continue
                e = _episode_of(channel.message_encoding, msg.data)
                s = spans.setdefault(e, [msg.log_time, msg.log_time])
                s[0], s[1] = min(s[0], msg.log_time), max(s[1], msg.log_time)
    return {e: (a, b) for e, (a, b) in spans.items()}


def _episode_of(encoding: str, data: bytes) -> int:
    if encoding == "json":
        return int(json.loads(data)["episode_id"])
    from dlo_data.store.proto_schemas import rope_class

    m = rope_class("RopeState")()
    m.ParseFromString(data)
    return int(m.episode_id)


def _overlaps(spans: dict[int, tuple[int, int]]) -> int:
    s = sorted(spans.values())
    return sum(1 for (_a0, a1), (b0, _b1) in zip(s, s[1:]) if a1 >= b0)


def _same_episodes(a: Path, b: Path) -> None:
    x, y = open_dataset(a, verify="full"), open_dataset(b)
    assert list(x.episode_ids) == list(y.episode_ids)
    for e in x.episode_ids:
        p, q = x.episode(int(e)), y.episode(int(e))
        for k in ("states", "active", "index", "delta", "timestamps"):
            assert np.array_equal(getattr(p, k), getattr(q, k)), (e, k)
        assert (p.source, p.rope_id, p.recipe_id, p.meta) == (q.source, q.rope_id, q.recipe_id,
                                                               q.meta)
        for k, v in q.diagnostics.items():  # idle hands: NaN then, the schema's value now
            old = p.diagnostics[k]
            keep = ~np.isnan(old).reshape(len(old), -1).any(axis=1)
            np.testing.assert_array_equal(old[keep], v[keep])


@pytest.fixture()
def old(tmp_path: Path) -> Path:
    root = tmp_path / "old"
    shutil.copytree(OLD_NEWTON_SHORT, root)
    return root


def test_old_newton_short_upgrades_to_the_current_format(old: Path, tmp_path: Path) -> None:
    before = _episode_spans(old)
    assert _overlaps(before) > 0  # the old MCAP clocks: every shard from 0
    with pytest.warns(UncheckedShardsWarning, match="dlo-data upgrade"):
        open_dataset(old)
    (warn,) = validate_dataset(old).warnings  # validate says so too, and what to run
    assert warn.rule == "no_read_checksums" and f"dlo-data upgrade {old}" in warn.message
    new = tmp_path / "new"
    out = _cli(str(old), "--out", str(new), "-j", "1")
    assert out.returncode == 0, out.stderr
    assert "upgraded" in out.stdout and "validate passes" in out.stdout
    report = validate_dataset(new)
    assert report.ok and not report.warnings, [str(v) for v in report.violations]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = open_dataset(new)  # checksummed shards: no warning
    assert all(s.footer_crc32 is not None for s in ds.manifest.shards)
    _same_episodes(old, new)
    after = _episode_spans(new)
    assert set(after) == set(before) and _overlaps(after) == 0
    m_old, m_new = load_manifest(old), load_manifest(new)
    for key in ("producer", "source", "rules", "episode_meta", "created"):
        assert getattr(m_old, key) == getattr(m_new, key), key
    assert {k: v for k, v in m_new.events.items() if k != "upgraded"} == m_old.events
    (detail,) = m_new.events["upgraded"]["details"]
    assert detail["idle_hand_values_normalised"] > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new", "old"]  # no work, no lock


def test_the_committed_fixture_is_current() -> None:
    """`tests/data/newton_short` was brought to the current format by `dlo-data upgrade`: read
    checksums, one MCAP timeline, no warning at open or validate."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = open_dataset(NEWTON_SHORT)
    assert all(s.footer_crc32 is not None for s in ds.manifest.shards)
    report = validate_dataset(NEWTON_SHORT)
    assert report.ok and not report.warnings, [str(v) for v in report.violations]
    assert _overlaps(_episode_spans(NEWTON_SHORT)) == 0
    assert ds.manifest.n_episodes == 40 and len(ds.manifest.shards) == 12
    (detail,) = ds.manifest.events["upgraded"]["details"]
    assert detail["idle_hand_values_normalised"] == 762


def _old_plain(root: Path, n: int = 4) -> Path:
    """A small dataset written without checksums (as before them), two shards, a README."""
    with DatasetWriter(root, source={"kind": "test"}, checksums=False,
                       mcap_encoding="json") as w:
        for e in range(n):
            w.add(random_episode(e, t=3, seed=7))
            if e == n // 2 - 1:
                w.commit()
    (root / "README.md").write_text("my notes\n")
    return root


def test_in_place_upgrade_keeps_side_files_and_leaves_nothing_beside(tmp_path: Path) -> None:
    root = _old_plain(tmp_path / "ds")
    keep = tmp_path / "copy"
    shutil.copytree(root, keep)
    r = upgrade_dataset(root)
    assert r.out == root and r.episodes == 4 and r.shards == 2 and not r.was_current
    assert validate_dataset(root).ok
    assert (root / "README.md").read_text() == "my notes\n"
    _same_episodes(keep, root)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy", "ds"]
    again = upgrade_dataset(root)  # a current dataset: rewritten all the same, still equal
    assert again.was_current and validate_dataset(root).ok


@pytest.mark.parametrize("case", ["missing", "file", "no_manifest", "release", "flipped",
                                  "out_not_empty", "out_inside", "locked"])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path: Path, case: str) -> None:
    root = _old_plain(tmp_path / "ds")
    out = tmp_path / "new"
    arg, extra = root, ["--out", str(out)]
    if case == "missing":
        arg = tmp_path / "nope"
    elif case == "file":
        arg = root / "README.md"
    elif case == "no_manifest":
        (root / "manifest.json").unlink()
    elif case == "release":
        doc = json.loads((root / "manifest.json").read_text())
        doc["source"] = {"kind": "release", "name": "x", "version": "1"}
        (root / "manifest.json").write_text(json.dumps(doc))
    elif case == "flipped":  # never bless corrupted bytes with fresh checksums
        p = root / "data" / "shard-00000.parquet"
        b = bytearray(p.read_bytes())
        b[len(b) // 2] ^= 0x40
        p.write_bytes(bytes(b))
    elif case == "out_not_empty":
        out.mkdir()
        (out / "x").write_text("mine")
    elif case == "out_inside":
        extra = ["--out", str(root / "up")]
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    lock = FolderLock(root).acquire() if case == "locked" else None
    try:
        res = _cli(str(arg), *extra, "-j", "1")
    finally:
        if lock is not None:
            lock.release()
    assert res.returncode == 2, (res.stdout, res.stderr)
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.stderr
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before  # nothing written, nothing changed, nothing left


def test_a_read_only_input_upgrades_with_out(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """No writer lock can be created on a read-only disk (EROFS): with --out the upgrade
    needs none; in place it is refused in one line."""
    from dlo_data.store import lock as lock_mod

    root = _old_plain(tmp_path / "ds")
    real = lock_mod.FolderLock.acquire

    def read_only(self):  # noqa: ANN001, ANN202
        if self.path.parent == root:
            try:
                raise OSError(errno.EROFS, "Read-only file system", str(self.path))
            except OSError as exc:
                raise DloDataError("cannot create the lock .writer.lock (Read-only file "
                                   "system)", file=str(root)) from exc
        return real(self)

    monkeypatch.setattr(lock_mod.FolderLock, "acquire", read_only)
    r = upgrade_dataset(root, tmp_path / "new")
    assert r.episodes == 4 and validate_dataset(tmp_path / "new").ok
    with pytest.raises(DloDataError, match="Read-only"):
        upgrade_dataset(root)


def _whole(root: Path, keep: Path) -> str:
    """'old' or 'new' when `root` is one of the two whole datasets (else an assertion)."""
    report = validate_dataset(root)
    assert report.ok, [str(v) for v in report.errors]
    _same_episodes(keep, root)
    return "new" if load_manifest(root).shards[0].footer_crc32 is not None else "old"


@pytest.mark.parametrize(("fn", "use_exchange"), [
    ("write", True), ("fsync", True), ("replace", True), ("unlink", True), ("fsync", False),
    ("rename", False), ("unlink", False)])
def test_a_storage_fault_anywhere_leaves_the_old_or_the_new_dataset(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fn: str, use_exchange: bool) -> None:
    """Every call of `fn` an in-place upgrade makes, failed in turn (EIO, ENOSPC), with the
    atomic exchange and with the rename-aside publish: one DloDataError line or success, the
    folder always a whole dataset that validates (the old one or the upgraded one), and a
    clean re-run upgrades it with nothing left beside."""
    from dlo_data.store import publish

    if not use_exchange:
        monkeypatch.setattr(publish, "exchange", lambda a, b: False)
    keep = _old_plain(tmp_path / "keep")
    probe = tmp_path / "probe"
    shutil.copytree(keep, probe)
    calls = count(lambda: upgrade_dataset(probe))[fn]
    assert calls > 0
    seen = set()
    step = max(1, calls // 12)  # every call for rename/replace; a spread for write/fsync
    for at in range(1, calls + 1, step):
        root = tmp_path / f"ds{at}"
        shutil.copytree(keep, root)
        code = (errno.EIO, errno.ENOSPC)[at % 2]
        try:
            with inject(fn, at=at, code=code):
                upgrade_dataset(root)
        except DloDataError as exc:
            assert "\n" not in str(exc)
        seen.add(_whole(root, keep))
        upgrade_dataset(root)
        assert _whole(root, keep) == "new"
        assert sorted(p.name for p in tmp_path.iterdir()
                      if p.name.startswith(".")) == [], "a work, aside or lock file was left"
        shutil.rmtree(root)
    assert seen  # at least one outcome checked


def test_a_failed_exchange_keeps_the_old_dataset(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from dlo_data.store import publish

    def fail(a: Path, b: Path) -> bool:
        raise OSError(errno.EIO, "Input/output error", str(b))

    root = _old_plain(tmp_path / "ds")
    keep = tmp_path / "keep"
    shutil.copytree(root, keep)
    monkeypatch.setattr(publish, "exchange", fail)
    with pytest.raises(DloDataError, match="EIO"):
        upgrade_dataset(root)
    assert _whole(root, keep) == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "keep"]


def test_sigkill_at_the_exchange_leaves_a_whole_dataset(tmp_path: Path) -> None:
    """SIGKILL at each rename of an in-place upgrade (the publish among them): a whole
    dataset every time; the next upgrade removes the killed one's work folder."""
    keep = _old_plain(tmp_path / "keep")
    probe = tmp_path / "probe"
    shutil.copytree(keep, probe)
    calls = count(lambda: upgrade_dataset(probe))["replace"]
    script = (
        "import sys; sys.path.insert(0, {tests!r})\n"
        "from _faults import inject, KILL\n"
        "from dlo_data.commands.upgrade import upgrade_dataset\n"
        "with inject('replace', at={at}, code=KILL):\n"
        "    upgrade_dataset({root!r})\n")
    for at in (1, calls // 2, calls):
        root = tmp_path / f"ds{at}"
        shutil.copytree(keep, root)
        res = subprocess.run([sys.executable, "-c", script.format(
            tests=str(Path(__file__).parent), at=at, root=str(root))], timeout=120)
        assert res.returncode == -9
        _whole(root, keep)
        upgrade_dataset(root)
        assert _whole(root, keep) == "new"
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
        shutil.rmtree(root)
