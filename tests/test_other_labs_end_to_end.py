"""Issue 35's 'Done when', small: the three kinds of other labs' data (state arrays with 3D moves,
a motion-capture chain with a fixed end, feature points + end-effector poses) ingest with at most
a profile, options and a hook, validate, release with figures in well under a minute, and read
back equal through HF `datasets` and pandas with their units visible in the Parquet files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _other_labs import KINDS, make_three, mocap_times

from dlo_data.release.card import parse_card
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return make_three(tmp_path_factory.mktemp("labs"))


def test_each_kind_ingests_validates_and_releases_with_figures(made: dict[str, Path]) -> None:
    for kind, steps in KINDS.items():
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
    np.testing.assert_array_equal(df["timestamp"], mocap_times())
    meta = pq.read_schema(real).field("state").metadata
    assert meta[b"unit"] == b"m" and json.loads(meta[b"shape"]) == [70, 3]
    assert json.loads(pq.read_metadata(real).metadata[b"dlo_data.fields"])["state"]["frame"] \
        == "table"


@pytest.mark.slow
def test_at_the_issues_sizes_each_kind_releases_in_under_a_minute_readably(
        tmp_path: Path) -> None:
    """Issue 35's own files were 4,297 MuJoCo steps, motion-capture takes of 500 frames and a
    6,000-step Obi recording (876 s to release, a solid black example figure). Measured on the
    2-core shared VM: ingest + release 17 s, of which the release 6.5 s."""
    Image = pytest.importorskip("PIL.Image")
    sizes = {"mujoco": 4297, "mocap": 500, "obi": 6000}
    made = make_three(tmp_path, sizes)
    for kind, steps in sizes.items():
        assert validate_dataset(made[kind]).ok, kind
        assert open_dataset(made[kind]).manifest.n_transitions == steps, kind
    assert float((tmp_path / "release_s").read_text()) < 60
    fig = made["rel"] / "figures" / "examples.png"
    dark = (np.asarray(Image.open(fig).convert("L")) < 60).mean()
    assert dark < 0.15, f"{dark:.0%} of the example figure is near black"
