"""The shards load with HF `datasets` and give the same numbers as our loaders."""

from __future__ import annotations

from pathlib import Path

import datasets
import numpy as np
import pytest
import torch
from loader_fixtures import make_records, write_dataset

from dlo_data.torch_data import TransitionDataset
from dlo_data.torch_data.hf import (
    hf_features,
    hf_transition_batch,
    hf_transition_rows,
    load_hf_dataset,
    parquet_files,
)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    recs = make_records(8, [5, 3, 7, 2, 6, 4, 1, 5], seed=8)
    return write_dataset(tmp_path_factory.mktemp("hf") / "ds", recs,
                         target_shard_bytes=12 * 900)


def test_features_describe_state_arrays() -> None:
    f = hf_features()
    assert f["state"] == datasets.List(datasets.Value("float32"), length=210)
    assert f["left_delta"] == datasets.List(datasets.Value("float32"), length=2)
    assert f["episode_id"] == datasets.Value("int64")


def test_plain_load_dataset_gives_our_numbers(root: Path, tmp_path: Path) -> None:
    files = parquet_files(root)
    assert len(files) > 1
    plain = datasets.load_dataset("parquet", data_files=files, split="train",
                                  cache_dir=str(tmp_path / "plain")).with_format("numpy")
    ours = load_hf_dataset(root, cache_dir=tmp_path / "hf").with_format("torch")
    assert ours.features == hf_features()
    rows = hf_transition_rows(root)
    ds = TransitionDataset(root, cache_dir=tmp_path / "cache")
    assert len(rows) == len(ds)
    mine = ds[np.arange(len(ds))]
    theirs = hf_transition_batch(ours, rows)
    for k in ("state", "next_state", "active", "index", "delta", "episode_id", "step"):
        torch.testing.assert_close(theirs[k], mine[k], rtol=0, atol=0, msg=k)
    # the untyped load agrees too (same floats, bit for bit)
    st = np.stack(plain["state"][rows.tolist()]).reshape(-1, 70, 3)
    np.testing.assert_array_equal(st, mine["state"].numpy())
