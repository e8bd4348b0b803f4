"""One real run: all of it in train, said up front; an episode-level split on request, with a
warning; per-config / per-split HF access (`load_hf_dataset`, `hf_transition_rows`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dlo_data.store.manifest import load_manifest
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode


def _inputs(base: Path) -> tuple[Path, Path]:
    sim, real = base / "sim", base / "real"
    with DatasetWriter(sim, source={"kind": "sim"}, write_mcap=False) as w:
        for e in range(20):
            w.add(random_episode(e, 3, seed=1, rope_id="sim"))
    with DatasetWriter(real, source={"kind": "real", "format": "tuples"}, write_mcap=False) as w:
        for e in range(20):  # one MPC run of 20 episodes
            rec = random_episode(e, 2 + e % 3, seed=2, source="real", rope_id="blue")
            rec.recipe_id = "collect_00"
            w.add(rec)
    return sim, real


def _release(sim: Path, real: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dlo_data.cli", "release", str(sim), str(real),
                           "--out", str(out), "--no-figures", "--no-mcap", *extra],
                          capture_output=True, text=True)


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("realsplit")
    sim, real = _inputs(base)
    return {"base": base, "sim": sim, "real": real}


def test_one_run_goes_to_train_and_says_so_up_front(made: dict[str, Path]) -> None:
    rel = made["base"] / "REL"
    r = _release(made["sim"], made["real"], rel)
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if "warning:" in ln]
    assert len(warn) == 1 and "real: no test or validation split" in warn[0]
    assert "1 run(s)" in warn[0] and "--group-real-by episode" in warn[0]
    release = load_manifest(rel).source["release"]
    assert list(release["splits"]["real"]) == ["train"]
    card = (rel / "README.md").read_text()
    top = card[card.index("\n# "):card.index("## Quick start")]  # before any code or detail
    assert "> **Splits:** real: no test or validation split" in top
    from dlo_data.errors import DloDataError
    from dlo_data.torch_data.hf import hf_transition_rows

    with pytest.raises(DloDataError, match="config 'real' has no split 'test'"):
        hf_transition_rows(rel, config="real", split="test")


def test_episode_level_split_for_real_data_warns_and_loads(made: dict[str, Path]) -> None:
    datasets = pytest.importorskip("datasets")
    import torch

    from dlo_data.torch_data import TransitionDataset
    from dlo_data.torch_data.hf import hf_transition_batch, hf_transition_rows, load_hf_dataset

    rel = made["base"] / "REL-ep"
    r = _release(made["sim"], made["real"], rel, "--group-real-by", "episode")
    assert r.returncode == 0, r.stderr
    assert "split by episode" in r.stderr and "optimistic" in r.stderr
    release = load_manifest(rel).source["release"]
    assert {"train", "test"} <= set(release["splits"]["real"])
    assert "one by one" in (rel / "README.md").read_text()
    cache = made["base"] / "hf"
    test = datasets.load_dataset(str(rel), "real", split="test", cache_dir=str(cache))
    d = release["splits"]["real"]["test"]
    assert test.num_rows == d["rows"] and set(test.unique("episode_id")) == set(d["episode_ids"])
    # per-config / per-split rows, numbered as load_dataset numbers that split
    for config, split in (("real", "test"), ("real", "train"), ("sim", "validation")):
        rows = hf_transition_rows(rel, config=config, split=split)
        assert len(rows) == release["splits"][config][split]["transitions"]
        hf = load_hf_dataset(rel, config=config, split=split, cache_dir=cache).with_format("torch")
        plain = datasets.load_dataset(str(rel), config, split=split, cache_dir=str(cache))
        assert np.array_equal(np.flatnonzero(plain["has_action"]), rows)
        got = hf_transition_batch(hf, rows)
        mine = TransitionDataset(rel, source=config, split=split, cache_dir=made["base"] / "c")
        want = mine[np.arange(len(mine))]
        order = np.lexsort((want["step"].numpy(), want["episode_id"].numpy()))
        mine_order = np.lexsort((got["step"].numpy(), got["episode_id"].numpy()))
        for k in ("state", "next_state", "active", "index", "delta"):
            torch.testing.assert_close(got[k][mine_order], want[k][order], rtol=0, atol=0)
