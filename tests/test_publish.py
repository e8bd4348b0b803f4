"""Publishing a release or an export (issue 33, items 1 and 2): `--overwrite` never loses both
the old and the new output, two builds of one output never both succeed, and every storage
fault is one line with nothing left behind.

The faults come from tests/_faults.py: each call of os.write / fsync / replace / rename /
unlink that a release makes is failed in turn (ENOSPC and EIO alternately), or SIGKILLs the
process there.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from _faults import CODES, FUNCTIONS, count, inject
from _release_helpers import write_sim_input

from dlo_data.errors import DloDataError
from dlo_data.export.lerobot import export_lerobot
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.verify import verify_release
from dlo_data.store import publish
from dlo_data.store.lock import OutputLock
from dlo_data.store.manifest import load_manifest
from dlo_data.store.oserrors import StorageError

TESTS = Path(__file__).parent
REPO = TESTS.parent


@pytest.fixture(autouse=True)
def _own_verify_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DLO_DATA_CACHE", str(tmp_path / "cache"))


def _opts(version: str, overwrite: bool = False) -> ReleaseOptions:
    return ReleaseOptions(name="pub", version=version, figures=False, jobs=1,
                          overwrite=overwrite)


def _version(rel: Path) -> str:
    return load_manifest(rel).source["version"]


def _siblings(base: Path) -> list[str]:
    return sorted(p.name for p in base.iterdir() if p.name != "cache")


@pytest.fixture()
def old_release(tmp_path: Path) -> tuple[Path, Path]:
    sim = write_sim_input(tmp_path / "sim", 6, 3)
    rel = tmp_path / "REL"
    build_release([sim], rel, _opts("0.1.0"))
    return sim, rel


def test_exchange_swaps_two_folders_atomically(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "x").write_text("A")
    (b / "x").write_text("B")
    if not publish.exchange(a, b):
        pytest.skip("renameat2(RENAME_EXCHANGE) is not available here (the fallback is tested)")
    assert (a / "x").read_text() == "B" and (b / "x").read_text() == "A"


@pytest.mark.parametrize("use_exchange", [True, False], ids=["exchange", "rename-aside"])
def test_overwrite_replaces_the_old_release_and_leaves_nothing(
        old_release: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch,
        use_exchange: bool) -> None:
    sim, rel = old_release
    if not use_exchange:
        monkeypatch.setattr(publish, "exchange", lambda a, b: False)
    build_release([sim], rel, _opts("0.2.0", overwrite=True))
    assert _version(rel) == "0.2.0"
    assert verify_release(rel).ok
    assert _siblings(rel.parent) == ["REL", "sim"]


def _check_after_fault(sim: Path, rel: Path, versions: set[str]) -> None:
    """The output is a whole release (old or new), and a clean re-run leaves nothing else."""
    assert _version(rel) in versions
    assert verify_release(rel).ok, verify_release(rel).errors[:3]
    build_release([sim], rel, _opts("9.0.0", overwrite=True))
    assert _version(rel) == "9.0.0"
    assert _siblings(rel.parent) == ["REL", "sim"]


@pytest.mark.parametrize("use_exchange", [True, False], ids=["exchange", "rename-aside"])
def test_every_storage_fault_in_a_release_overwrite_is_one_line_and_loses_nothing(
        old_release: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch,
        use_exchange: bool) -> None:
    sim, rel = old_release
    if not use_exchange:
        monkeypatch.setattr(publish, "exchange", lambda a, b: False)
    calls = count(lambda: build_release([sim], rel, _opts("0.1.0", overwrite=True)))
    assert calls["fsync"] > 10 and calls["replace"] > 5 and calls["unlink"] > 5
    failed = fired = 0
    for name in FUNCTIONS:
        for at in range(1, calls[name] + 1):
            code = CODES[at % 2]
            before = _version(rel)
            with inject(name, at, code) as fault:
                try:
                    build_release([sim], rel, _opts("0.2.0", overwrite=True))
                except DloDataError as exc:
                    msg = str(exc)
                    assert "\n" not in msg and "Traceback" not in msg
                    if isinstance(exc, StorageError):
                        assert errno.errorcode[code] in msg, msg
                    failed += 1
            fired += fault.fired  # the count of a run varies a little (verify's record)
            _check_after_fault(sim, rel, {before, "0.2.0"})
    assert fired >= 0.9 * sum(calls.values())
    assert failed >= calls["fsync"] - 2  # a failed fsync fails the release


def test_every_storage_fault_in_an_export_overwrite_loses_nothing(tmp_path: Path) -> None:
    sim = write_sim_input(tmp_path / "sim", 6, 3)
    out = tmp_path / "LR"
    export_lerobot(sim, out)
    info = out / "meta" / "info.json"
    calls = count(lambda: export_lerobot(sim, out, overwrite=True))
    for name in FUNCTIONS:
        for at in range(1, calls[name] + 1):
            with inject(name, at, CODES[at % 2]):
                try:
                    export_lerobot(sim, out, overwrite=True)
                except DloDataError as exc:
                    assert "\n" not in str(exc)
            assert json.loads(info.read_text())["total_episodes"] == 6
            export_lerobot(sim, out, overwrite=True)
            assert _siblings(tmp_path) == ["LR", "sim"]


_KILLER = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from pathlib import Path
    from _faults import KILL, inject
    from dlo_data.release.build import ReleaseOptions, build_release
    from dlo_data.store import publish
    if {aside!r}:
        publish.exchange = lambda a, b: False
    opts = ReleaseOptions(name="pub", version="0.2.0", figures=False, jobs=1, overwrite=True)
    with inject({name!r}, {at}, KILL):
        build_release([Path({sim!r})], Path({rel!r}), opts)
    """)


@pytest.mark.parametrize("aside", [False, True], ids=["exchange", "rename-aside"])
def test_a_release_killed_anywhere_in_its_publish_keeps_a_whole_release(
        old_release: tuple[Path, Path], aside: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGKILL at each rename of the publish and at the removals after it: the output is the
    old or the new release, or (killed between the two renames of the fallback) the next
    build puts the old one back; the next build then succeeds and leaves nothing else."""
    sim, rel = old_release
    with monkeypatch.context() as m:
        if aside:
            m.setattr(publish, "exchange", lambda a, b: False)
        calls = count(lambda: build_release([sim], rel, _opts("0.1.0", overwrite=True)))
    points = [("rename", k) for k in range(1, calls["rename"] + 1)]
    points += [("replace", calls["replace"]), ("unlink", calls["unlink"] - 1),
               ("unlink", calls["unlink"])]
    if aside:
        assert calls["rename"] == 2  # aside, then in
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    restored = 0
    for name, at in points:
        code = _KILLER.format(tests=str(TESTS), aside=aside, name=name, at=at, sim=str(sim),
                              rel=str(rel))
        proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == -9, (name, at, proc.stderr[-2000:])
        if not rel.exists():  # killed between the renames: only the aside copy holds it
            assert aside and name == "rename"
            with publish.claim_output(rel) as notes:
                assert any("restored" in n for n in notes)
            restored += 1
        assert _version(rel) in {"0.1.0", "0.2.0", "9.0.0"}
        assert verify_release(rel).ok
        _check_after_fault(sim, rel, {"0.1.0", "0.2.0", "9.0.0"})
    assert restored == (1 if aside else 0)  # killed between "aside" and "in"


def test_a_second_build_of_one_output_is_refused_while_the_first_holds_it(
        old_release: tuple[Path, Path]) -> None:
    sim, rel = old_release
    new = rel.parent / "NEW"
    with OutputLock(new):
        with pytest.raises(DloDataError, match="another release or export is writing") as e:
            build_release([sim], new, _opts("0.1.0"))
        assert f"pid {os.getpid()}" in str(e.value)
        with pytest.raises(DloDataError, match="another release or export is writing"):
            export_lerobot(sim, new)
        assert not new.exists()
    build_release([sim], new, _opts("0.1.0"))  # free again
    assert _siblings(rel.parent) == ["NEW", "REL", "sim"]


def test_two_concurrent_releases_into_one_output_never_both_succeed(tmp_path: Path) -> None:
    """The issue's race: two `dlo-data release` runs without --overwrite into one folder both
    exited 0 and the later replaced the earlier. Now exactly one succeeds; the other is one
    line, exit 2."""
    sim = write_sim_input(tmp_path / "sim", 30, 4)
    env = {**os.environ, "PYTHONPATH": str(REPO), "DLO_DATA_CACHE": str(tmp_path / "cache")}
    for k in range(2):
        out = tmp_path / f"R{k}"
        cmd = [sys.executable, "-m", "dlo_data.cli", "release", str(sim), "--out", str(out),
               "--no-figures", "--jobs", "1"]
        procs = [subprocess.Popen([*cmd, "--version", f"1.{v}.0"], env=env, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)
                 for v in range(2)]
        results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
        codes = sorted(rc for rc, _, _ in results)
        assert codes == [0, 2], results
        won = next(k for k, (rc, _, _) in enumerate(results) if rc == 0)
        _, _, err = results[1 - won]
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert "another release or export" in err or "exists" in err, err
        assert _version(out) == f"1.{won}.0"  # the one that said it succeeded is the one there


def test_the_lock_file_removed_by_its_holder_never_lets_two_in(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    """B opens the lock file, A then releases (and removes it), B gets its flock on the
    removed file: B must notice and lock the current file, else a third build C would lock a
    fresh file beside B."""
    out = tmp_path / "OUT"
    a = OutputLock(out).acquire()
    real_open = os.open
    state = {"done": False}

    def open_then_release_a(*args, **kwargs):  # noqa: ANN002, ANN003
        fd = real_open(*args, **kwargs)
        if not state["done"]:
            state["done"] = True
            a.release()
        return fd

    monkeypatch.setattr(os, "open", open_then_release_a)
    b = OutputLock(out).acquire()
    monkeypatch.setattr(os, "open", real_open)
    assert b.held and b.path.exists()
    with pytest.raises(DloDataError, match="another release or export"):
        OutputLock(out).acquire()
    b.release()
    assert not b.path.exists()


def test_a_storage_error_through_the_cli_is_one_line_exit_2(old_release: tuple[Path, Path]
                                                            ) -> None:
    sim, rel = old_release
    code = textwrap.dedent(f"""
        import errno, sys
        sys.path.insert(0, {str(TESTS)!r})
        from _faults import inject
        from dlo_data.cli import main
        sys.argv = ["dlo-data", "release", {str(sim)!r}, "--out", {str(rel)!r},
                    "--no-figures", "--jobs", "1", "--overwrite", "--version", "0.3.0"]
        with inject("fsync", 4, errno.ENOSPC):
            main()
        """)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "ENOSPC" in lines[0] and "free there" in lines[0] and "needed" in lines[0]
    assert _version(rel) == "0.1.0" and verify_release(rel).ok
    assert _siblings(rel.parent) == ["REL", "sim"]


def test_a_bare_os_error_reaching_the_cli_is_one_line(tmp_path: Path) -> None:
    code = textwrap.dedent("""
        import errno, sys
        import dlo_data.cli as cli
        def boom(**kw):
            raise OSError(errno.EIO, "Input/output error", "/data/x.parquet")
        cli.app = boom
        cli.main()
        """)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: /data/x.parquet: EIO: Input/output error"

