"""Issue 35's 'Done when', small: the three kinds of other labs' data (state arrays with 3D moves,
a motion-capture chain with a fixed end, feature points + end-effector poses) ingest with at most
a profile, options and a hook, validate, release with figures in well under a minute, and read
back equal through HF `datasets` and pandas with their units visible in the Parquet files."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _ingest_helpers import rope_state

from dlo_data.ingest import from_arrays, ingest
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.card import parse_card
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset

HOOKS = '''
import numpy as np

def mujoco(fields, state):
    """[link, dx, dy, dz] of one gripper: a 3D move, of which the schema keeps the plane."""
    a = np.asarray(fields["action"])
    return {"left_active": True, "left_index": int(a[0]), "left_delta": [a[1], a[2]]}

def obi(fields, state):
    """Two end-effector poses (x, y, z, qx, qy, qz, qw): the nearest point to each hand."""
    poses = np.asarray(fields["action"]).reshape(2, 7)
    now, nxt = np.asarray(fields["points"]), np.asarray(fields["points_next"])  # 10 points, m
    out = {}
    for h, name in enumerate(("left", "right")):
        i = int(np.argmin(np.linalg.norm(state[:, :2] - poses[h, :2], axis=1)))
        k = int(np.argmin(np.linalg.norm(now[:, :2] - poses[h, :2], axis=1)))
        out[f"{name}_active"] = True
        out[f"{name}_index"] = i
        out[f"{name}_delta"] = (nxt[k, :2] - now[k, :2]).tolist()
    return out
'''


def _walk(n: int, seed: int, points: int = 70) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rope_state(rng)
    out = [s]
    for _ in range(n - 1):
        s = s.copy()
        s[:, :2] += rng.uniform(-0.005, 0.005, size=2)
        out.append(s)
    st = np.stack(out)
    return st[:, np.linspace(0, 69, points).round().astype(int)] if points != 70 else st


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("labs")
    (base / "hooks.py").write_text(HOOKS)
    # 1. a 70-link MuJoCo rope: states + [link, dx, dy, dz] actions, 3D moves
    st = _walk(9, 1)
    ctrl = np.column_stack([np.full(8, 20.0), np.full(8, 0.004), np.full(8, -0.002),
                            np.full(8, 0.03)])
    np.savez(base / "mujoco.npz", qpos=st, ctrl=ctrl)
    ingest(base / "mujoco.npz", base / "mujoco", fmt="states", profile=RopeProfile(
        source="sim", states_key="qpos", actions_key="ctrl", measured_by="simulation",
        action_hook=f"{base / 'hooks.py'}:mujoco"))
    # 2. motion capture: 13 markers in mm, one end fixed, the far end pulled; times in Unix s
    n = 13
    mk = np.stack([np.linspace(0, 600.0, n), np.zeros(n), np.full(n, 5.0)], axis=1)
    markers = np.stack([mk + np.outer(np.linspace(0, 1, n), [2.0 * k, 1.0 * k, 0]) for k in
                        range(8)])
    target = np.full((7, 2, 3), np.nan)
    target[:, 0] = markers[:7, 12] + [2.0, 1.0, 40.0]
    np.savez(base / "mocap.npz", states=markers, active=np.array([[True, False]] * 7),
             index=np.array([[12, -1]] * 7), target=target,
             timestamps=1766390400.0 + 0.01 * np.arange(8))
    ingest(base / "mocap.npz", base / "mocap", fmt="states", profile=RopeProfile(
        units="mm", resample=True, segment_length=0.6 / 69, spacing_tolerance=0.2,
        measured_by="motion-capture"))
    # 3. Obi rows: length, 10 feature points, two end-effector poses, straight from Python
    pts = _walk(7, 3, points=10)
    poses = np.concatenate([np.c_[pts[:, 2], np.zeros((7, 3)), np.ones(7)],
                            np.c_[pts[:, 7], np.zeros((7, 3)), np.ones(7)]], axis=1)
    from_arrays(base / "obi", pts, actions=poses, name="obi_run", source="sim", resample=True,
                segment_length=float(np.linalg.norm(np.diff(pts[0], axis=0), axis=1).sum()
                                     / 69), states_key="points",
                measured_by="simulation", action_hook=f"{base / 'hooks.py'}:obi")
    start = time.perf_counter()
    build_release([base / "mujoco", base / "mocap", base / "obi"], base / "REL",
                  ReleaseOptions(name="labs", mcap=False, jobs=1))
    (base / "release_s").write_text(str(time.perf_counter() - start))
    return {"base": base, "mujoco": base / "mujoco", "mocap": base / "mocap",
            "obi": base / "obi", "rel": base / "REL"}


def test_each_kind_ingests_validates_and_releases_with_figures(made: dict[str, Path]) -> None:
    for kind, steps in (("mujoco", 8), ("mocap", 7), ("obi", 6)):
        assert validate_dataset(made[kind]).ok, kind
        assert open_dataset(made[kind]).manifest.n_transitions == steps, kind
    out = made["rel"]
    assert float((made["base"] / "release_s").read_text()) < 60
    card = (out / "README.md").read_text()
    assert "Newton" not in card and "SAM3" not in card
    assert "motion capture" in card and "`obi`" in card
    assert (out / "figures" / "examples.png").stat().st_size > 10_000
    assert "newton-physics" not in parse_card(card)["tags"]


def test_read_back_equal_in_hf_and_pandas_with_units(made: dict[str, Path]) -> None:
    datasets = pytest.importorskip("datasets")
    rel = made["rel"]
    real = next((rel / "data" / "real").glob("*.parquet"))
    hf = datasets.load_dataset("parquet", data_files=str(real), split="train")
    df = pq.read_table(real).to_pandas()
    ep = open_dataset(made["mocap"]).episode(0)
    states = np.stack(hf.with_format("numpy")["state"]).reshape(-1, 70, 3)
    np.testing.assert_array_equal(states, ep.states)
    np.testing.assert_array_equal(np.stack(df["state"]).reshape(-1, 70, 3), ep.states)
    np.testing.assert_array_equal(df["timestamp"], 1766390400.0 + 0.01 * np.arange(8))
    meta = pq.read_schema(real).field("state").metadata
    assert meta[b"unit"] == b"m" and json.loads(meta[b"shape"]) == [70, 3]
    assert json.loads(pq.read_metadata(real).metadata[b"dlo_data.fields"])["state"]["frame"] \
        == "table"
