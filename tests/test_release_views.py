"""`dlo-data view` and `dlo-data plot` produce real images of a dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dlo_data.cli import app
from dlo_data.errors import DloDataError, MissingDependencyError
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode
from dlo_data.views import FOXGLOVE_LAYOUT

pytest.importorskip("matplotlib")
Image = pytest.importorskip("PIL.Image")
runner = CliRunner()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("views") / "ds"
    with DatasetWriter(root, source={"kind": "sim"}) as w:
        for e in range(3):
            w.add(random_episode(e, 5, seed=1))
    return root


def test_view_png_and_gif(dataset: Path, tmp_path: Path) -> None:
    png, gif = tmp_path / "ep.png", tmp_path / "ep.gif"
    for out in (png, gif):
        r = runner.invoke(app, ["view", str(dataset), "--episode", "1", "--out", str(out)])
        assert r.exit_code == 0, r.output
    with Image.open(png) as im:
        assert im.size[0] > 300 and np.unique(np.asarray(im.convert("L"))).size > 20  # not blank
    with Image.open(gif) as im:
        assert im.n_frames == 6  # one frame per state: T + 1


def test_view_mp4_writes_or_refuses_cleanly(dataset: Path, tmp_path: Path) -> None:
    from dlo_data.views.episode import view_episode

    out = tmp_path / "ep.mp4"
    try:
        view_episode(dataset, 0, out)
    except MissingDependencyError as exc:
        assert "gif" in str(exc) and not out.exists()
    else:
        assert out.stat().st_size > 1000
    assert not list(tmp_path.glob(".tmp-*"))


def test_view_refuses_bad_suffix_and_episode(dataset: Path, tmp_path: Path) -> None:
    from dlo_data.views.episode import view_episode

    with pytest.raises(DloDataError, match="png"):
        view_episode(dataset, 0, tmp_path / "ep.jpg")
    with pytest.raises(DloDataError, match="no episode 99"):
        view_episode(dataset, 99, tmp_path / "ep.png")


def test_plot_writes_the_card_figures(dataset: Path, tmp_path: Path) -> None:
    r = runner.invoke(app, ["plot", str(dataset), "--out", str(tmp_path / "figs")])
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in (tmp_path / "figs").glob("*.png"))
    assert names == ["action_split.png", "delta_magnitude.png", "examples.png", "grasp_index.png"]
    for p in (tmp_path / "figs").glob("*.png"):
        with Image.open(p) as im:
            assert np.unique(np.asarray(im.convert("L"))).size > 10


def test_foxglove_layout_names_the_mcap_topics() -> None:
    layout = json.loads(FOXGLOVE_LAYOUT.read_text())
    topics = layout["configById"]["3D!rope"]["topics"]
    assert {"/rope/points", "/rope/scene"} <= set(topics)


def test_hand_colours_are_the_same_in_viewer_pictures_and_mcap():
    import re

    from dlo_data.store import mcap_shard
    from dlo_data.views.draw import HAND_COLORS

    js = (Path(__file__).resolve().parents[1] / "dlo_data" / "serve" / "static"
          / "viewer.js").read_text()
    viewer = re.search(r'left: "(#[0-9a-f]{6})", right: "(#[0-9a-f]{6})"', js).groups()
    assert tuple(HAND_COLORS) == viewer
    for hand, hexa in zip(("left", "right"), viewer):
        c = mcap_shard._HAND_COLORS[hand]
        rgb = tuple(round(255 * c[k]) for k in "rgb")
        assert rgb == tuple(int(hexa[i : i + 2], 16) for i in (1, 3, 5))
