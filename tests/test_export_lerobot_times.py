"""LeRobot exports keep full-precision times (issue 35 item 5): LeRobot 0.7.1 hands a float64
scalar feature out as float32 (`torch.tensor` of a Python float, in `hf_transform_to_torch`),
so absolute Unix times in `dlo.timestamp` all read 1766390400.0; `dlo.timestamp_ns` (int64)
comes through exactly. scripts/test_lerobot.sh checks the same with LeRobot 0.7.1 itself."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from dlo_data.export.lerobot import export_lerobot, to_nanoseconds
from dlo_data.lerobot_format import FEATURES, TIMESTAMP_NS
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode

T0 = 1766390400.0


def test_nanoseconds_are_exact_for_absolute_unix_times() -> None:
    t = T0 + np.array([0.0, 0.001, 0.123456789, 1.5, -0.25]) + 1e-7
    ns = to_nanoseconds(t)
    assert ns.dtype == np.int64
    for a, b in zip(t, ns):  # the nearest nanosecond of the float's exact value
        assert int(b) == round(Fraction(float(a)) * 10**9)
    assert to_nanoseconds(np.array([-0.25]))[0] == -250_000_000


def test_lerobot_hands_out_the_times_exactly(tmp_path: Path) -> None:
    datasets = pytest.importorskip("datasets")
    torch = pytest.importorskip("torch")
    with DatasetWriter(tmp_path / "ds", source={"kind": "real"}, write_mcap=False) as w:
        for e in range(2):
            ep = random_episode(e, 4, seed=1, source="real")
            ep.timestamps = T0 + 100 * e + 0.001 * np.arange(5) + 1e-6
            w.add(ep)
    export_lerobot(tmp_path / "ds", tmp_path / "lr")
    assert FEATURES[TIMESTAMP_NS]["dtype"] == "int64"
    hf = datasets.load_dataset("parquet", data_files=str(tmp_path / "lr" / "data" / "*" /
                                                         "*.parquet"), split="train")
    rows = hf[:]
    # what LeRobot's hf_transform_to_torch does with every non-image value
    got_ns = [torch.tensor(x) for x in rows[TIMESTAMP_NS]]
    got_f = [torch.tensor(x) for x in rows["dlo.timestamp"]]
    want = np.concatenate([T0 + 100 * e + 0.001 * np.arange(5) + 1e-6 for e in range(2)])
    assert all(g.dtype == torch.int64 for g in got_ns)
    assert [int(g) for g in got_ns] == to_nanoseconds(want).tolist()
    assert np.allclose([int(g) / 1e9 for g in got_ns], want, rtol=0, atol=1e-6)
    assert got_f[0].dtype == torch.float32 and len({float(g) for g in got_f}) < len(want)
    np.testing.assert_array_equal(rows["dlo.timestamp"], want)  # the Parquet float64 is exact


def test_the_episode_clock_is_float32_safe_and_its_start_exact(tmp_path: Path) -> None:
    """`dlo.episode_time` (float32 s since the episode's first state) keeps 1 ms steps of an
    absolute Unix clock that float32 collapses; `dlo.episode_start_ns` (int64) anchors it."""
    import pyarrow.parquet as pq

    from dlo_data.lerobot_format import EPISODE_START_NS, EPISODE_TIME

    with DatasetWriter(tmp_path / "ds", source={"kind": "real"}, write_mcap=False) as w:
        for e in range(3):
            ep = random_episode(e, 6, seed=2, source="real")
            ep.timestamps = T0 + 3600.0 * e + 0.001 * np.arange(7)
            w.add(ep)
    export_lerobot(tmp_path / "ds", tmp_path / "lr")
    assert FEATURES[EPISODE_TIME]["dtype"] == "float32"
    assert FEATURES[EPISODE_START_NS]["dtype"] == "int64"
    t = pq.read_table(sorted((tmp_path / "lr" / "data").rglob("*.parquet")))
    rel = t.column(EPISODE_TIME).to_numpy()
    start = t.column(EPISODE_START_NS).to_numpy()
    assert rel.dtype == np.float32 and start.dtype == np.int64
    times = np.concatenate([T0 + 3600.0 * e + 0.001 * np.arange(7) for e in range(3)])
    first = np.repeat(times[::7], 7)
    np.testing.assert_array_equal(rel, (times - first).astype(np.float32))
    np.testing.assert_allclose(rel, np.tile(0.001 * np.arange(7), 3), rtol=0, atol=1e-6)
    assert len(np.unique(rel)) == 7  # float32 of the absolute times: 1 value an episode
    want = to_nanoseconds(T0 + 3600.0 * np.arange(3))
    np.testing.assert_array_equal(start, np.repeat(want, 7))
    assert t.schema.field(EPISODE_TIME).metadata[b"unit"] == b"s"
