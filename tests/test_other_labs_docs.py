"""docs/ingest.md, 'Three other labs' files, as they are', run as written (issue 35: a user of
another lab gets in from the docs alone, no converter): the page's three `dlo-data ingest`
commands and its `hooks.py`, on files of the shapes the page names (MuJoCo rollouts, an HDF5
motion-capture take in mm in the room frame with Unix times, Obi (300, 117) rows), each ingest
exits 0 and validates, and `dlo-data release` of the three writes its figures."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from _ingest_helpers import rope_state

from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset

DOC = Path(__file__).resolve().parent.parent / "docs" / "ingest.md"
SECTION = "## Three other labs' files, as they are"
CLI = [sys.executable, "-m", "dlo_data.cli"]


def _blocks() -> tuple[list[list[str]], str]:
    """The section's shell commands (continuations joined, comments dropped) and hooks.py."""
    text = DOC.read_text().split(SECTION, 1)[1].split("\n## ", 1)[0]
    shell, python = re.findall(r"```(?:python)?\n(.*?)```", text, flags=re.S)[:2]
    joined = shell.replace("\\\n", " ")
    cmds = [shlex.split(line) for line in joined.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]
    return cmds, python


def _walk(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    """(n, 70, 3) states of a rope moved rigidly in the plane, up to 4 mm a step."""
    s = rope_state(rng)
    s[:, :2] *= scale
    out = [s]
    for _ in range(n - 1):
        s = s.copy()
        s[:, :2] += rng.uniform(-0.004, 0.004, size=2)
        out.append(s)
    return np.stack(out)


def _files(tmp: Path) -> None:
    rng = np.random.default_rng(35)
    (tmp / "runs").mkdir()
    for r in range(2):  # MuJoCo rollouts: 12 mm capsules, [body, dx, dy, dz] controls
        xpos = _walk(rng, 41, scale=1.2)
        ctrl = np.column_stack([np.full(40, 20 + r), rng.uniform(-0.01, 0.01, (40, 2)),
                                np.full(40, 0.03)])
        np.savez(tmp / "runs" / f"run{r}.npz", xpos=xpos, ctrl=ctrl)
    # motion capture: 13 markers of a 600 mm chain, marker 0 clamped, marker 12 moved by a hand
    k = np.arange(500.0)
    base = np.stack([np.linspace(0, 600.0, 13), np.zeros(13), np.full(13, 765.0)], axis=1)
    pull = 8 * np.sin(k / 40)
    markers = np.stack([base + np.outer(np.linspace(0, 1, 13), [2 * p, p, 0]) for p in pull])
    with h5py.File(tmp / "take01.h5", "w") as f:
        f["markers"] = markers
        f["time"] = 1766390400.0 + 0.01 * k
    # Obi rows: length | 10 points | 10 velocities | 2 poses (7) | 2 twists | points t+1
    st = _walk(rng, 301)[:, np.linspace(0, 69, 10).round().astype(int)]
    chord = np.linalg.norm(np.diff(st[0], axis=0), axis=1).sum()
    st[:, :, :2] *= 0.007246 * 69 / chord  # a 0.5 m rope, as the page's --segment-length says
    pts = st.reshape(301, 30)
    rows = np.zeros((300, 117))
    rows[:, 0] = 0.007246 * 69
    rows[:, 1:31] = pts[:-1]
    for c, p in ((61, 2), (68, 7)):  # end effectors at feature points 2 and 7, unit quaternion
        rows[:, c:c + 3] = st[:-1, p]
        rows[:, c + 6] = 1.0
    rows[:, 87:117] = pts[1:]
    np.save(tmp / "obi_rope.npy", rows)


@pytest.mark.slow
def test_the_pages_three_commands_ingest_validate_and_release(tmp_path: Path) -> None:
    cmds, hooks = _blocks()
    assert len(cmds) == 3 and all(c[:2] == ["dlo-data", "ingest"] for c in cmds), cmds
    (tmp_path / "hooks.py").write_text(hooks)
    _files(tmp_path)
    outs = []
    for cmd in cmds:
        res = subprocess.run([*CLI, *cmd[1:], "--no-progress"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, (cmd, res.stdout[-2000:], res.stderr[-2000:])
        out = tmp_path / cmd[cmd.index("--out") + 1]
        assert validate_dataset(out).ok, cmd
        outs.append(out)
    steps = [open_dataset(o).manifest.n_transitions for o in outs]
    assert steps == [80, 499, 299], steps  # every frame kept: 2 x 40 steps, 500 - 1, 300 - 1
    res = subprocess.run([*CLI, "release", *map(str, outs), "--out", str(tmp_path / "REL"),
                          "--no-mcap"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "REL" / "figures" / "examples.png").stat().st_size > 10_000
    assert "motion capture" in (tmp_path / "REL" / "README.md").read_text()
