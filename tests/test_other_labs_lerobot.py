"""Issue 35's 'Done when', the read-back half: each of the three kinds of other labs' data
(tests/_other_labs.py: MuJoCo state arrays with 3D moves, a motion-capture chain with a fixed
end, Obi feature points + end-effector poses), ingested and released, reads back equal in HF
`datasets`, pandas and LeRobot 0.7.1's own `LeRobotDataset` (`dlo-data export --format
lerobot`), with the units visible in the Parquet field metadata; and the export's clock keeps
full precision in LeRobot (item 5): `dlo.timestamp_ns` and `dlo.episode_start_ns` (int64) exact,
`dlo.episode_time` (float32 seconds since the episode's first state) within float32's rounding.

LeRobot 0.7.1 needs Python 3.12, so its part runs in its own venv: the interpreter named by
$DLO_DATA_LEROBOT_PYTHON, else that of the venv scripts/test_lerobot.sh builds ($LEROBOT_VENV,
default `.cache/lerobot-venv`); without either that test SKIPs and says how to run it. A named
interpreter that cannot import lerobot 0.7.1 fails the test (a CI that asked for the check never
passes without it).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _other_labs import KINDS, make_three

from dlo_data.export.lerobot import export_lerobot, to_nanoseconds
from dlo_data.store.reader import open_dataset

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parent.parent
LEROBOT_VERSION = "0.7.1"

READ = r'''
"""In lerobot's venv: every frame of the export through LeRobotDataset, into one npz."""
import sys
from pathlib import Path

import lerobot
import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

root, out = Path(sys.argv[1]), Path(sys.argv[2])
ds = LeRobotDataset("local/dlo-labs", root=root)
keys = ("observation.state", "action", "episode_index", "frame_index", "timestamp",
        "dlo.episode_id", "dlo.timestamp", "dlo.timestamp_ns", "dlo.episode_time",
        "dlo.episode_start_ns", "dlo.is_real")
got = {k: [] for k in keys}
for i in range(len(ds)):
    item = ds[i]
    for k in keys:
        got[k].append(item[k].numpy())
# a DataLoader batch too: what training code sees
batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=len(ds))))
np.savez(out, version=np.array(lerobot.__version__), fps=np.array(ds.fps),
         n_episodes=np.array(ds.num_episodes),
         batch_state=batch["observation.state"].numpy(),
         batch_ns=batch["dlo.timestamp_ns"].numpy(),
         **{k.replace(".", "__"): np.stack(v) for k, v in got.items()},
         **{"dtype__" + k.replace(".", "__"): np.array(str(got[k][0].dtype)) for k in keys})
'''


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = make_three(tmp_path_factory.mktemp("labs"))
    export_lerobot(out["rel"], out["base"] / "LR")
    out["lr"] = out["base"] / "LR"
    return out


def _by_states(root: Path) -> dict[bytes, object]:
    """Episodes of a dataset or release keyed by their first state's bytes."""
    ds = open_dataset(root)
    eps = [ds.episode(int(e)) for e in ds.episode_ids]
    return {np.ascontiguousarray(ep.states[0]).tobytes(): ep for ep in eps}


def _pairs(made: dict[str, Path]) -> list[tuple[str, object, object]]:
    """(kind, input episode, release episode) for every episode of the three inputs."""
    rel = _by_states(made["rel"])
    out = []
    for kind in KINDS:
        for key, ep in _by_states(made[kind]).items():
            assert key in rel, f"{kind} episode {ep.episode_id} not in the release"
            out.append((kind, ep, rel[key]))
    assert {k for k, _, _ in out} == set(KINDS)
    return out


def _actions(ep) -> np.ndarray:
    """An episode's actions as the export's 8 numbers a frame (the last frame: idle)."""
    a = np.zeros((len(ep.states), 8), dtype=np.float32)
    for h in range(2):
        a[:-1, 4 * h] = ep.active[:, h]
        a[:-1, 4 * h + 1] = ep.index[:, h]
        a[:-1, 4 * h + 2: 4 * h + 4] = ep.delta[:, h]
    return a


def test_each_kind_reads_back_equal_from_the_release_in_hf_and_pandas(made) -> None:
    datasets = pytest.importorskip("datasets")
    import pandas as pd

    files = sorted((made["rel"] / "data").rglob("*.parquet"))
    hf = datasets.load_dataset("parquet", data_files=[str(f) for f in files],
                               split="train").with_format("numpy")
    df = pd.concat([pq.read_table(f).to_pandas() for f in files])
    hf_eid, df_eid = np.asarray(hf["episode_id"]), df["episode_id"].to_numpy()
    hf_state, hf_time = np.stack(hf["state"]), np.asarray(hf["timestamp"])
    for kind, src, ep in _pairs(made):
        rows = np.flatnonzero(hf_eid == ep.episode_id)
        np.testing.assert_array_equal(hf_state[rows].reshape(-1, 70, 3), src.states, kind)
        np.testing.assert_array_equal(hf_time[rows], src.timestamps, kind)
        sub = df[df_eid == ep.episode_id]
        np.testing.assert_array_equal(np.stack(sub["state"]).reshape(-1, 70, 3), src.states)
        np.testing.assert_array_equal(sub["timestamp"].to_numpy(), src.timestamps, kind)
        moved = sub["left_active"].to_numpy()[:-1].astype(bool)
        np.testing.assert_array_equal(moved, src.active[:, 0], kind)
    for f in files:  # units, shape and frame in every file a pandas user opens
        meta = pq.read_schema(f).field("state").metadata
        assert meta[b"unit"] == b"m" and json.loads(meta[b"shape"]) == [70, 3], f
        assert pq.read_schema(f).field("timestamp").metadata[b"unit"] == b"s", f


def _lerobot_rows(made: dict[str, Path]) -> dict[str, np.ndarray]:
    """The export's data files as pandas reads them, in frame order."""
    import pandas as pd

    files = sorted((made["lr"] / "data").rglob("*.parquet"))
    df = pd.concat([pq.read_table(f).to_pandas() for f in files]).sort_values("index")
    return {c: np.stack(df[c].to_numpy()) if df[c].dtype == object else df[c].to_numpy()
            for c in df.columns}


def _check_frames(made: dict[str, Path], rows: dict[str, np.ndarray], where: str) -> None:
    """The frames of every input episode in the export equal the input: states bit for bit,
    actions, and the clock (int64 nanoseconds exact, float32 episode time to its rounding)."""
    for kind, src, ep in _pairs(made):
        sel = np.flatnonzero(rows["dlo.episode_id"].reshape(-1) == ep.episode_id)
        assert len(sel) == len(src.states), (where, kind)
        np.testing.assert_array_equal(rows["frame_index"].reshape(-1)[sel],
                                      np.arange(len(sel)))
        np.testing.assert_array_equal(rows["observation.state"][sel].reshape(-1, 70, 3),
                                      src.states.astype(np.float32), f"{where} {kind}")
        np.testing.assert_array_equal(rows["action"][sel].reshape(-1, 8), _actions(src))
        ns = rows["dlo.timestamp_ns"].reshape(-1)[sel]
        assert ns.dtype == np.int64, where
        np.testing.assert_array_equal(ns, to_nanoseconds(src.timestamps), f"{where} {kind}")
        start = rows["dlo.episode_start_ns"].reshape(-1)[sel]
        assert start.dtype == np.int64 and (start == to_nanoseconds(src.timestamps[:1])).all()
        rel_t = rows["dlo.episode_time"].reshape(-1)[sel]
        want = (src.timestamps - src.timestamps[0]).astype(np.float32)
        np.testing.assert_array_equal(rel_t.astype(np.float32), want, f"{where} {kind}")
        # absolute time from the two float32-safe parts, to float32's rounding of the offset
        back = start / 1e9 + rel_t.astype(np.float64)
        np.testing.assert_allclose(back, src.timestamps, rtol=0, atol=1e-6)


def test_the_lerobot_export_reads_back_equal_in_hf_and_pandas_with_units(made) -> None:
    datasets = pytest.importorskip("datasets")
    rows = _lerobot_rows(made)
    _check_frames(made, rows, "pandas")
    files = [str(f) for f in sorted((made["lr"] / "data").rglob("*.parquet"))]
    hf = datasets.load_dataset("parquet", data_files=files, split="train").with_format("numpy")
    _check_frames(made, {k: np.asarray(hf[k]) for k in rows}, "HF datasets")
    # a torch batch of HF datasets (as a DataLoader sees it): floats come out float32, which
    # is why the clocks are int64 nanoseconds and a float32-safe episode time
    batch = hf.with_format("torch")[0:len(hf)]
    assert batch["dlo.timestamp"].dtype.is_floating_point and \
        str(batch["dlo.timestamp"].dtype) == "torch.float32"
    _check_frames(made, {k: batch[k].numpy() for k in rows}, "HF datasets torch batch")
    schema = pq.read_schema(files[0])
    state = schema.field("observation.state").metadata
    assert state[b"unit"] == b"m" and json.loads(state[b"shape"]) == [70, 3]
    assert state[b"frame"] == b"table"
    assert schema.field("dlo.timestamp_ns").metadata[b"unit"] == b"ns"
    assert schema.field("dlo.episode_time").metadata[b"unit"] == b"s"
    assert b"dx (m)" in schema.field("action").metadata[b"layout"]
    doc = json.loads(pq.read_metadata(files[0]).metadata[b"dlo_data.fields"])
    assert doc["observation.state"]["unit"] == "m"  # what duckdb / polars show of the file


def _lerobot_python() -> tuple[str, bool]:
    """(interpreter, named): $DLO_DATA_LEROBOT_PYTHON, else the python of the venv
    scripts/test_lerobot.sh builds ($LEROBOT_VENV, default `.cache/lerobot-venv`)."""
    named = os.environ.get("DLO_DATA_LEROBOT_PYTHON")
    if named:
        return named, True
    venv = Path(os.environ.get("LEROBOT_VENV") or REPO / ".cache" / "lerobot-venv")
    return str(venv / "bin" / "python"), False


def test_each_kind_reads_back_equal_in_lerobot_071(made, tmp_path: Path) -> None:
    py, named = _lerobot_python()
    if not named and not Path(py).is_file():
        pytest.skip("no LeRobot 0.7.1 venv (it needs Python 3.12): run scripts/test_lerobot.sh "
                    "once, or set DLO_DATA_LEROBOT_PYTHON to a python with lerobot==0.7.1")
    out = tmp_path / "lerobot.npz"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_CACHE": str(tmp_path / "hf"),
           "HF_LEROBOT_HOME": str(tmp_path / "lrhome")}
    env.pop("PYTHONPATH", None)  # the venv reads the export alone, not this checkout
    res = subprocess.run([py, "-c", READ, str(made["lr"]), str(out)], capture_output=True,
                         text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    got = np.load(out)
    assert str(got["version"]) == LEROBOT_VERSION
    assert int(got["n_episodes"]) == sum(1 for _ in _pairs(made))
    rows = {k.replace("__", "."): got[k] for k in got.files
            if not k.startswith(("dtype__", "batch_")) and got[k].ndim > 0}
    # what LeRobot hands out: int64 stays int64, every float becomes float32
    assert str(got["dtype__dlo__timestamp_ns"]) == "int64"
    assert str(got["dtype__dlo__episode_start_ns"]) == "int64"
    assert str(got["dtype__dlo__episode_time"]) == "float32"
    assert str(got["dtype__dlo__timestamp"]) == "float32"  # why the int64 fields exist
    _check_frames(made, rows, "LeRobot 0.7.1")
    np.testing.assert_array_equal(got["batch_state"], rows["observation.state"])
    np.testing.assert_array_equal(got["batch_ns"].reshape(-1),
                                  rows["dlo.timestamp_ns"].reshape(-1))
    lr_t = rows["timestamp"].reshape(-1)
    np.testing.assert_allclose(lr_t, rows["frame_index"].reshape(-1) / int(got["fps"]),
                               atol=1e-6)
