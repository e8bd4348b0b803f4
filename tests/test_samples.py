"""The shipped samples (samples/) ingest through the CLI into valid datasets, and the script that
made them (scripts/make_samples.py) still makes exactly them."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from dlo_data.store.reader import open_dataset

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "samples"
HAND_WRITTEN = {"README.md"}  # in samples/ but not made by the script


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dlo_data.cli", *args], capture_output=True,
                          text=True, cwd=REPO)


def _ingest_and_validate(src: Path, fmt: str, out: Path) -> None:
    run = _cli("ingest", str(src), "--format", fmt, "--out", str(out), "--json")
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads(run.stdout)
    assert (summary["recordings_ok"], summary["recordings_skipped"]) == (1, 0), summary
    assert summary["rejected"] == {}, summary
    check = _cli("validate", str(out))
    assert check.returncode == 0, check.stdout + check.stderr
    assert ": OK" in check.stdout, check.stdout


def test_tuples_sample_ingests_into_a_valid_dataset(tmp_path):
    out = tmp_path / "ds"
    _ingest_and_validate(SAMPLES / "tuples", "tuples", out)
    ds = open_dataset(out)
    assert (ds.n_episodes, ds.n_transitions) == (1, 6)
    ep = ds.episode(0)
    first = np.load(SAMPLES / "tuples" / "collect_000" / "tuple_000.npz")
    np.testing.assert_allclose(ep.states[0], first["s_obs"], atol=1e-6)
    assert (ep.active.sum(axis=1) == 1).all()  # one hand grasps one segment per step
    np.testing.assert_allclose(ep.states[:, :, 2], 0.005, atol=1e-9)  # flat on the table


def test_rgbd_sample_ingests_into_a_valid_dataset(tmp_path):
    out = tmp_path / "ds"
    _ingest_and_validate(SAMPLES / "rgbd", "rgbd", out)
    ds = open_dataset(out)
    assert (ds.n_episodes, ds.n_transitions) == (1, 3)
    ep = ds.episode(0)
    rows = [json.loads(x) for x in
            (SAMPLES / "rgbd" / "episode_000" / "actions.jsonl").read_text().splitlines()]
    for t, row in enumerate(rows):
        assert ep.active[t].tolist() == [row["left_active"], row["right_active"]]
        np.testing.assert_allclose(ep.delta[t], [row["left_delta"], row["right_delta"]],
                                   atol=1e-7)
    np.testing.assert_allclose(ep.timestamps, [0.0, 2.0, 4.0, 6.0])


def _decoded(path: Path) -> dict[str, np.ndarray]:
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    from PIL import Image

    return {"image": np.asarray(Image.open(io.BytesIO(path.read_bytes())))}


def test_make_samples_reproduces_the_shipped_files(tmp_path):
    out = tmp_path / "samples"
    run = subprocess.run([sys.executable, str(REPO / "scripts" / "make_samples.py"), "--out",
                          str(out)], capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0, run.stdout + run.stderr

    def files(root: Path) -> set[str]:
        return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}

    shipped = files(SAMPLES) - HAND_WRITTEN
    assert files(out) == shipped
    for rel in sorted(shipped):
        a, b = (SAMPLES / rel).read_bytes(), (out / rel).read_bytes()
        if a == b:
            continue
        # compressed bytes may differ with the zlib version: then the contents must still match
        assert rel.endswith((".npz", ".png")), f"{rel} differs from the shipped file"
        got, want = _decoded(out / rel), _decoded(SAMPLES / rel)
        assert got.keys() == want.keys(), rel
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"{rel}: {k}")


def test_samples_stay_small():
    total = sum(p.stat().st_size for p in SAMPLES.rglob("*") if p.is_file())
    assert total < 1_500_000, f"samples/ holds {total} bytes"
