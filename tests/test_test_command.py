"""The test command's footprint on the user's machine: no system package upgraded as a side
effect (a run as root once pulled 115 apt packages for Chromium, upgrading systemd and perl).

scripts/find_chromium.sh runs here with fakes for apt-get, id and python3 on PATH, so nothing
is installed: it must simulate first and install only when no installed package would change.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "find_chromium.sh"


def _fake_bin(tmp: Path, simulated: str) -> Path:
    bin_dir = tmp / "bin"
    bin_dir.mkdir()
    log = tmp / "apt.log"
    (bin_dir / "apt-get").write_text(
        "#!/bin/sh\n"
        f"echo \"$*\" >> {log}\n"
        "case \" $* \" in *' -s '*) cat <<'EOF'\n" + simulated + "\nEOF\n;; esac\n")
    (bin_dir / "id").write_text("#!/bin/sh\necho 0\n")  # as root
    (bin_dir / "python3").write_text("#!/bin/sh\nexit 1\n")  # Playwright's browser: none
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    # only the tools the script uses, not /usr/bin: a Chromium installed on this machine (CI's
    # test.sh installs Debian's before pytest runs) must not be found by the script under test
    for tool in ("bash", "sh", "awk", "tr", "cat", "timeout"):
        found = shutil.which(tool)
        assert found, tool
        (bin_dir / tool).symlink_to(found)
    return bin_dir


def _run(tmp: Path, simulated: str) -> tuple[str, list[str]]:
    bin_dir = _fake_bin(tmp, simulated)
    env = {"PATH": str(bin_dir), "HOME": str(tmp)}
    out = subprocess.run(["bash", "-c", f"source {SCRIPT}; echo \"found=$DLO_DATA_CHROMIUM\""],
                         capture_output=True, text=True, env=env, cwd=tmp, timeout=60)
    assert out.returncode == 0, out.stderr
    log = (tmp / "apt.log").read_text().splitlines() if (tmp / "apt.log").exists() else []
    return out.stdout, log


def test_chromium_is_not_installed_when_it_would_upgrade_installed_packages(tmp_path):
    said, log = _run(tmp_path, "Inst libnss3 (2:3.87 Debian:12)\n"
                               "Inst systemd [252.30-1] (252.36-1 Debian:12)\n"
                               "Inst perl [5.36.0-7] (5.36.0-7+deb12u2 Debian:12)\n"
                               "Inst chromium (131.0 Debian:12)")
    assert "SKIPPED" in said and "systemd perl" in said
    assert not [x for x in log if x.startswith("install") and " -s " not in f" {x} "], log


def test_chromium_is_installed_without_upgrades_when_nothing_installed_changes(tmp_path):
    said, log = _run(tmp_path, "Inst libnss3 (2:3.87 Debian:12)\nInst chromium (131.0 Debian:12)")
    installs = [x for x in log if x.startswith("install -y")]
    assert installs and "--no-upgrade" in installs[0] and "--no-install-recommends" in installs[0]
    assert "installed Debian's chromium" in said


def test_a_chromium_given_by_the_user_is_used_as_is(tmp_path):
    bin_dir = _fake_bin(tmp_path, "")
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "DLO_DATA_CHROMIUM": "/opt/my/chrome",
           "HOME": str(tmp_path)}
    out = subprocess.run(["bash", "-c", f"source {SCRIPT}; echo \"found=$DLO_DATA_CHROMIUM\""],
                         capture_output=True, text=True, env=env, timeout=60)
    assert "found=/opt/my/chrome" in out.stdout
    assert not (tmp_path / "apt.log").exists()


def test_the_lerobot_venv_is_built_only_when_asked(tmp_path):
    """The 6 GB LeRobot venv is CI's (DLO_DATA_TEST_LEROBOT=1 in .ci/run), not every user's."""
    text = (REPO / "scripts" / "test.sh").read_text()
    guarded = text.split('if [ "${DLO_DATA_TEST_LEROBOT:-0}" = 1 ]; then', 1)
    assert len(guarded) == 2 and "bash scripts/test_lerobot.sh" not in guarded[0]
    assert "DLO_DATA_TEST_LEROBOT=1" in (REPO / ".ci" / "run").read_text()
