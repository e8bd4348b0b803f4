"""Read checksums: a flipped byte anywhere in a Parquet shard never reads as good data.

Property-style: 60 random single-byte flips (seeded) of one shard of a small dataset, each read
through every reader that decodes shards: `open_dataset` (the store reader), the service's
row-group reader, the torch `TransitionDataset` (column cache) and the remote byte-range reader.
Every read must either return exactly the original arrays or raise `DatasetCorruptError` naming
the shard; for shards written with read checksums every flip must in fact be detected.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DatasetCorruptError
from dlo_data.store.checksums import ROW_GROUP_KEY
from dlo_data.synthetic import random_episode

SEEDS = range(60)
SHARD = "data/shard-00000.parquet"
OLD_NEWTON_SHORT = Path(__file__).parent / "data" / "old_newton_short"  # before checksums


def _write(root: Path, *, checksums: bool = True) -> Path:
    # 8 episodes in one shard of 4 row groups, plus a second shard: flips hit data pages, page
    # headers, the footer and the magic bytes alike
    with DatasetWriter(root, source={"kind": "test"}, row_group_bytes=2 * 7 * 900,
                       checksums=checksums, write_mcap=False) as w:
        for e in range(8):
            w.add(random_episode(e, t=6, seed=3))
        w.commit()
        for e in range(8, 10):
            w.add(random_episode(e, t=6, seed=3))
    return root


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write(tmp_path_factory.mktemp("clean") / "ds")


def _flip(path: Path, seed: int) -> int:
    rng = np.random.default_rng(seed)
    data = bytearray(path.read_bytes())
    at = int(rng.integers(0, len(data)))
    data[at] ^= int(rng.integers(1, 256))
    path.write_bytes(bytes(data))
    return at


def _episodes(ds) -> dict[int, tuple[np.ndarray, ...]]:
    out = {}
    for e in ds.episode_ids:
        ep = ds.episode(int(e), diagnostics=False)
        out[int(e)] = (np.array(ep.states), ep.active.copy(), ep.index.copy(), ep.delta.copy(),
                       ep.timestamps.copy(), ep.source, ep.rope_id)
    return out


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        all(np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
            for x, y in zip(a[k], b[k])) for k in a)


def _outcome(read: Callable[[], Any], same: Callable[[Any], bool], shard: Path) -> str:
    """'same' (exactly the original), 'detected' (one clear line naming the shard); a silent
    wrong read fails the test."""
    try:
        got = read()
    except DatasetCorruptError as exc:
        assert str(shard) in str(exc) or shard.name in str(exc), exc
        assert "\n" not in str(exc)
        return "detected"
    assert same(got), "silent wrong read"
    return "same"


def test_the_footer_records_row_group_checksums(clean):
    import pyarrow.parquet as pq

    pf = pq.ParquetFile(clean / SHARD)
    spans = json.loads(pf.metadata.metadata[ROW_GROUP_KEY.encode()])
    assert len(spans) == pf.num_row_groups == 4
    assert spans[0][0] == 0 and all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
    entry = json.loads((clean / "manifest.json").read_text())["shards"][0]
    assert isinstance(entry["footer_crc32"], int)


def test_random_byte_flips_never_read_as_good_data(clean, tmp_path):
    import pyarrow.parquet as pq

    expected = _episodes(open_dataset(clean))
    outcomes: dict[str, list[str]] = {"open_dataset": [], "service": []}
    work = tmp_path / "ds"
    shutil.copytree(clean, work)
    shard = work / SHARD
    original = shard.read_bytes()
    footer_start = json.loads(pq.ParquetFile(shard).metadata.metadata[
        ROW_GROUP_KEY.encode()])[-1][1]
    hit = []
    for seed in SEEDS:
        hit.append(_flip(shard, seed))
        outcomes["open_dataset"].append(
            _outcome(lambda: _episodes(open_dataset(work)), lambda g: _same(g, expected), shard))
        outcomes["service"].append(
            _outcome(lambda: _episodes(open_dataset(work, fetch="row_group", max_groups=2)),
                     lambda g: _same(g, expected), shard))
        shard.write_bytes(original)
    for reader, got in outcomes.items():
        assert got.count("detected") == len(SEEDS), (reader, got)
    assert any(a < footer_start for a in hit) and any(a >= footer_start for a in hit)
    assert _same(_episodes(open_dataset(work)), expected)  # restored: reads clean again


def test_random_byte_flips_through_the_torch_column_cache(clean, tmp_path):
    torch = pytest.importorskip("torch")
    from dlo_data.torch_data import TransitionDataset

    cache = tmp_path / "cols"

    def batch(root: Path) -> dict[str, np.ndarray]:
        ds = TransitionDataset(root, cache_dir=cache)
        b = ds[torch.arange(len(ds))]
        return {k: v.numpy().copy() for k, v in b.items() if isinstance(v, torch.Tensor)}

    expected = batch(clean)  # the clean copy's cache now exists in `cache`
    detected = 0
    for seed in SEEDS[:20]:
        copy = tmp_path / f"copy-{seed}"
        shutil.copytree(clean, copy)
        _flip(copy / SHARD, seed)
        # same manifest as the clean copy: it must not be served the clean copy's cache
        same = lambda g: g.keys() == expected.keys() and all(  # noqa: E731
            np.array_equal(g[k], expected[k]) for k in expected)
        detected += _outcome(lambda c=copy: batch(c), same, copy / SHARD) == "detected"
        shutil.rmtree(copy)
    assert detected == 20


def test_random_byte_flips_through_remote_row_group_reads(clean, tmp_path):
    pytest.importorskip("fsspec")
    from dlo_data.remote import open_remote_dataset

    expected = _episodes(open_dataset(clean))
    work = tmp_path / "ds"
    shutil.copytree(clean, work)
    shard = work / SHARD
    original = shard.read_bytes()
    detected = 0
    for seed in SEEDS[:20]:
        _flip(shard, seed)

        def read(seed: int = seed) -> dict:
            ds = open_remote_dataset(work.as_uri(), tmp_path / f"c{seed}", fetch="row_group")
            return {e: v for e, v in _episodes(ds).items() if e < 8}  # shard 0 only

        first = {e: v for e, v in expected.items() if e < 8}
        detected += _outcome(read, lambda g, f=first: _same(g, f), shard) == "detected"
        shard.write_bytes(original)
    assert detected == 20


def test_stripped_checksums_are_corruption_not_an_old_file(clean, tmp_path):
    import pyarrow.parquet as pq

    from dlo_data.store.parquet_shard import GroupChecker

    work = tmp_path / "ds"
    shutil.copytree(clean, work)
    pq.write_table(pq.read_table(work / SHARD), work / SHARD, row_group_size=14)  # no checksums
    with pytest.raises(DatasetCorruptError, match="footer fails its CRC-32 check"):
        open_dataset(work, verify="none").episode(0)
    with pytest.raises(DatasetCorruptError, match="footer has none"):
        GroupChecker(pq.ParquetFile(work / SHARD), work / SHARD, footer_crc32=0)


def test_old_datasets_without_checksums_still_open(tmp_path):
    ds = open_dataset(OLD_NEWTON_SHORT)
    assert all(s.footer_crc32 is None for s in ds.manifest.shards)
    assert ds.n_episodes > 0 and next(ds.transitions()).state.shape[1:] == (70, 3)
    old = _write(tmp_path / "old", checksums=False)
    assert "footer_crc32" not in json.loads((old / "manifest.json").read_text())["shards"][0]
    new = _write(tmp_path / "new")
    assert _same(_episodes(open_dataset(old)), _episodes(open_dataset(new)))
