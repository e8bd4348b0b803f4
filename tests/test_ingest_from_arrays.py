"""`dlo_data.ingest.from_arrays(...)`: arrays in memory ingest like a `states` file (issue 35,
'What to do', first item: the Python entry point for anything else)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import nudge, rope_state

from dlo_data.ingest import IngestError, from_arrays
from dlo_data.store.manifest import load_manifest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset


def _trajectory(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = [rope_state(rng)]
    for _ in range(n - 1):
        s.append(nudge(s[-1], rng))
    return np.stack(s)


def _actions(t: int, per_m: float = 1000.0) -> dict[str, np.ndarray]:
    return {"active": np.array([[True, False]] * t), "index": np.array([[7, 0]] * t),
            "delta": np.tile([[0.01, -0.005], [0.0, 0.0]], (t, 1, 1)) * per_m}  # mm


def test_one_recording_in_millimetres_with_times(tmp_path: Path) -> None:
    st = _trajectory(6)
    t = 1766390400.0 + 0.01 * np.arange(6)
    summary = from_arrays(tmp_path / "ds", st * 1000.0, **_actions(5), timestamps=t,
                          units="mm", source="sim", name="mujoco_0")
    assert (summary.episodes, summary.transitions) == (1, 5) and not summary.rejected
    assert validate_dataset(tmp_path / "ds").ok
    ep = open_dataset(tmp_path / "ds").episode(0)
    np.testing.assert_allclose(ep.states, st, atol=1e-6)
    np.testing.assert_allclose(ep.delta[:, 0], [[0.01, -0.005]] * 5, atol=1e-7)
    np.testing.assert_array_equal(ep.timestamps, t)
    m = load_manifest(tmp_path / "ds")
    assert m.source["src"] == "from_arrays" and m.source["rope"]["units"] == "mm"
    assert next(iter(m.episode_meta.values()))["recording"] == "mujoco_0.npz"


def test_several_recordings_and_a_bad_state_splits(tmp_path: Path) -> None:
    a, b = _trajectory(5, 1), _trajectory(7, 2)
    b[3, :, 2] -= 0.02  # the whole rope 2 cm down: under the table
    summary = from_arrays(tmp_path / "ds", recordings={
        "a": {"states": a, **_actions(4, 1.0)}, "b": {"states": b, **_actions(6, 1.0)}})
    assert summary.rejected["below_table"] == 1
    assert "b.npz:states, frame 3" in str(summary.examples["below_table"])
    assert summary.recordings_ok == 2 and summary.transitions == 4 + 4


def test_bad_arguments_are_one_clear_error(tmp_path: Path) -> None:
    st = _trajectory(3)
    with pytest.raises(IngestError, match="needs states .* or recordings"):
        from_arrays(tmp_path / "x")
    with pytest.raises(IngestError, match="array 'states' has dtype <U"):
        from_arrays(tmp_path / "x", np.array([["a"]]), **_actions(2))
    with pytest.raises(IngestError, match="recording name '../up'"):
        from_arrays(tmp_path / "x", recordings={"../up": {"states": st}})
    with pytest.raises(IngestError, match="from_arrays: .*unexpected keyword.*unitz"):
        from_arrays(tmp_path / "x", st, **_actions(2), unitz="mm")
    with pytest.raises(IngestError, match="units 'inch'"):
        from_arrays(tmp_path / "x", st, **_actions(2), units="inch")
    assert not (tmp_path / "x").exists()
