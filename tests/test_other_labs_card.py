"""The card of a release of other labs' data only (issue 35, item 3, as a user reads it): its
quick start loads a config the release has, its limits make no claim about the paper's ropes,
the clock is named as the release's column, and a row array's point columns are said."""

from __future__ import annotations

import numpy as np
import pytest
from _ingest_helpers import nudge, rope_state

from dlo_data.ingest import from_arrays
from dlo_data.release.build import ReleaseOptions, build_release


def _states(n: int = 7, seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = [rope_state(rng)]
    for _ in range(n - 1):
        s.append(nudge(s[-1], rng))
    return np.stack(s)


def _actions(t: int) -> dict[str, np.ndarray]:
    return {"active": np.array([[True, False]] * t), "index": np.array([[5, 0]] * t),
            "delta": np.tile([[0.004, 0.0], [0.0, 0.0]], (t, 1, 1))}


@pytest.fixture(scope="module")
def card(tmp_path_factory: pytest.TempPathFactory) -> str:
    base = tmp_path_factory.mktemp("card")
    st = _states()
    from_arrays(base / "mocap", st, **_actions(6), name="take01", measured_by="motion-capture",
                timestamps=1766390400.0 + 0.01 * np.arange(7))
    rows = np.concatenate([np.full((7, 1), 0.69), st.reshape(7, -1), np.zeros((7, 14))], axis=1)
    from_arrays(base / "obi", rows, **_actions(6), name="obi", source="sim",
                states_key="rows", states_columns="1:211")
    build_release([base / "mocap"], base / "REL", ReleaseOptions(name="mocap", mcap=False,
                                                                  jobs=1, figures=False))
    build_release([base / "obi"], base / "REL2", ReleaseOptions(name="obi", mcap=False,
                                                                 jobs=1, figures=False))
    return (base / "REL" / "README.md").read_text() + "\n<<>>\n" + \
        (base / "REL2" / "README.md").read_text()


def test_quick_start_loads_a_config_the_release_has(card: str) -> None:
    real_only, sim_only = card.split("\n<<>>\n")
    assert 'load_dataset("<user>/mocap", "real", split="train")' in real_only
    assert '"sim"' not in real_only.split("## Quick start")[1].split("## Structure")[0]
    assert 'load_dataset("<user>/obi", "sim", split="train")' in sim_only


def test_no_claims_of_the_papers_ropes_and_the_clock_is_the_timestamp_column(card: str) -> None:
    real_only, sim_only = card.split("\n<<>>\n")
    for text in (real_only, sim_only):
        assert "stiffer than the simulated one" not in text
        assert "`dlo.timestamp`" not in text
    assert "`timestamp` column" in real_only
    assert "hand it out as float32" in real_only  # HF's numpy/torch formats collapse Unix times


def test_a_row_arrays_point_columns_are_said(card: str) -> None:
    sim_only = card.split("\n<<>>\n")[1]
    assert "columns 1:211 of each recorded row" in sim_only
