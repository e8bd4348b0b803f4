"""A release opens by URL (served and file://), sub-folders and all; traversal is still refused.

Releases lay their shards out as `data/<config>/<split>-NNNNN-of-MMMMM.parquet`; the remote path
rule once accepted no sub-folder, so every shared release failed to open by URL. The rule is one
function (`dlo_data.remote.paths`) used by the client and by the server.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _release_helpers import write_sim_input
from typer.testing import CliRunner

from dlo_data import open_dataset
from dlo_data.cli import app
from dlo_data.errors import DatasetCorruptError
from dlo_data.remote import resolve_dataset_path
from dlo_data.remote.paths import is_safe_dataset_path, path_problem

N_SIM, T_SIM = 24, 4


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real release (`dlo-data release`) of a synthetic sim dataset, under tmp/lab/REL."""
    base = tmp_path_factory.mktemp("relurl")
    sim = write_sim_input(base / "sim", N_SIM, T_SIM)
    rel = base / "lab" / "REL"
    r = CliRunner().invoke(app, ["release", str(sim), "--out", str(rel), "--name", "rope-url",
                                 "--version", "0.1.0", "--no-figures"])
    assert r.exit_code == 0, r.output
    paths = [s["parquet"]["path"] for s in json.loads((rel / "manifest.json").read_text())[
        "shards"]]
    assert any(p.count("/") >= 2 for p in paths), paths  # the sub-folder layout is exercised
    return rel


def _same(a, b) -> None:
    x, y = a.arrays(), b.arrays()
    assert x.keys() == y.keys()
    for k in y:
        np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_release_opens_by_file_url(release: Path, tmp_path: Path) -> None:
    remote = open_dataset(release.as_uri(), cache_dir=tmp_path / "cache")
    _same(remote, open_dataset(release))
    assert any("/" in s.parquet.path[len("data/"):] for s in remote.manifest.shards)


def test_release_opens_by_http_and_trains_by_split(release: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("starlette")
    pytest.importorskip("aiohttp")
    torch_data = pytest.importorskip("dlo_data.torch_data")
    from dlo_data.serve import BackgroundServer

    monkeypatch.setenv("DLO_DATA_CACHE", str(tmp_path / "cache"))
    with BackgroundServer([release.parent], log_level="critical") as srv:
        url = f"{srv.url}/d/lab/REL"
        _same(open_dataset(url), open_dataset(release))
        train = torch_data.TransitionDataset(url, split="train", cache_dir=tmp_path / "cols")
        local = torch_data.TransitionDataset(release, split="train", cache_dir=tmp_path / "c2")
        assert 0 < len(train) == len(local) < N_SIM * T_SIM
        pos = list(range(len(local)))
        a, b = train[pos], local[pos]
        for k in ("state", "next_state", "action"):
            np.testing.assert_array_equal(a[k].numpy(), b[k].numpy(), err_msg=k)


GOOD = ["data/shard-00000.parquet", "mcap/shard-00000.mcap",
        "data/sim/train-00000-of-00001.parquet", "mcap/real/test-00000-of-00002.mcap",
        "data/config=a/split=b/part-0.parquet"]
BAD = ["../secret.txt", "data/../../secret.parquet", "data/./x.parquet", "/etc/passwd",
       "data//x.parquet", "data\\..\\x.parquet", "C:/data/x.parquet", "data/C:x.parquet",
       "secret.parquet", "meta/x.parquet", "data/.hidden.parquet", "data/x.txt",
       "mcap/x.parquet", "data/", "data", "", "data/sim/%2e%2e/x.parquet",
       "data/a b.parquet", "data/x.parquet\n", None, 3]


@pytest.mark.parametrize("rel", GOOD)
def test_path_rule_accepts_dataset_layouts(rel: str) -> None:
    assert path_problem(rel) is None


@pytest.mark.parametrize("rel", BAD)
def test_path_rule_refuses_traversal_and_odd_paths(rel: object) -> None:
    assert not is_safe_dataset_path(rel)


@pytest.mark.parametrize("evil", ["data/sim/../../../../etc/passwd.parquet",
                                  "data/../manifest.parquet", "/etc/passwd.parquet"])
def test_release_manifest_with_traversal_is_refused_by_url(release: Path, tmp_path: Path,
                                                           evil: str) -> None:
    forged = tmp_path / "forged"
    forged.mkdir()
    doc = json.loads((release / "manifest.json").read_text())
    doc["shards"][0]["parquet"]["path"] = evil
    (forged / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetCorruptError, match="unsafe shard path"):
        resolve_dataset_path(forged.as_uri(), tmp_path / "cache")
    assert not list((tmp_path / "cache").rglob("*.parquet"))
