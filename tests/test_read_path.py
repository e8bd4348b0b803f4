"""One read path through the store (issue 32): only the store decodes dataset shards and reads
`manifest.json`; a shard's footer is checked once per open; splits and "is this a release" are
answered by the typed manifest."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import dlo_data
from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DatasetCorruptError, DloDataError
from dlo_data.store import checksums
from dlo_data.store.manifest import is_release_folder, load_manifest
from dlo_data.store.shard_reader import ShardOpenError, ShardReader
from dlo_data.synthetic import random_episode

PKG = Path(dlo_data.__file__).parent

# Modules outside the store that touch Parquet files themselves, and why each may.
PARQUET_OUTSIDE_STORE = {
    "ingest/lerobot.py": "reads LeRobot input recordings, not dataset shards",
    "export/lerobot.py": "reads back the LeRobot episode files it has just written",
    "remote/rowgroups.py": "byte-range reads of a remote shard, checked with store.checksums",
    "torch_data/hf.py": "hands release shards to HF datasets (read_schema of the first)",
    "validate.py": "labels of a shard already reported damaged, compared with the index only",
}
PARQUET_READ = re.compile(r"ParquetFile\(|pq\.read_table\(|\.read_row_group\(|pq\.read_schema\(|"
                          r"pq\.read_metadata\(|pyarrow\.dataset")
MANIFEST_READ = re.compile(r"(read_json|json\.loads?|loads_bounded|read_text|read_bytes|open)\(")
MANIFEST_NAME = re.compile(r"\bMANIFEST\b|manifest\.json|what=\"manifest\"")
MANIFEST_OUTSIDE_STORE = {
    "remote/mirror.py": "compares the mirrored manifest's bytes before rewriting it",
}


def _outside_store() -> list[Path]:
    return [p for p in PKG.rglob("*.py") if p.parent.name != "store"]


def test_only_the_store_decodes_dataset_shards() -> None:
    found = sorted(str(p.relative_to(PKG)) for p in _outside_store()
                   if PARQUET_READ.search(p.read_text()))
    assert found == sorted(PARQUET_OUTSIDE_STORE), found


def test_only_the_store_reads_manifest_json() -> None:
    found = sorted({str(p.relative_to(PKG)) for p in _outside_store()
                    for line in p.read_text().splitlines()
                    if MANIFEST_NAME.search(line) and MANIFEST_READ.search(line)})
    assert found == sorted(MANIFEST_OUTSIDE_STORE), found


def test_no_consumer_reads_the_manifest_as_a_raw_dict() -> None:
    """`ColumnStore.manifests_raw` stays for old callers, but nothing in the package parses
    the JSON dict: splits, release and producer questions go through the typed `Manifest`."""
    raw = re.compile(r"manifests_raw|\.to_dict\(\)\.get\(|\.to_dict\(\)\[")
    found = sorted(str(p.relative_to(PKG)) for p in _outside_store()
                   if any(raw.search(line) and "def manifests_raw" not in line
                          for line in p.read_text().splitlines()))
    assert found == [], found


class Counts:
    """Footer CRC-32 checks and ParquetFile opens, counted while patched in."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.footers = self.opens = 0
        check, init = checksums.ShardBytes.check_footer, pq.ParquetFile.__init__

        def counted_check(obj, crc32):  # noqa: ANN001, ANN202
            self.footers += 1
            return check(obj, crc32)

        def counted_init(obj, *a, **k):  # noqa: ANN001, ANN202
            self.opens += 1
            return init(obj, *a, **k)

        monkeypatch.setattr(checksums.ShardBytes, "check_footer", counted_check)
        monkeypatch.setattr(pq.ParquetFile, "__init__", counted_init)

    def reset(self) -> None:
        self.footers = self.opens = 0

    def __repr__(self) -> str:
        return f"footers={self.footers} opens={self.opens}"


@pytest.fixture
def two_shards(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}, target_shard_bytes=40_000) as w:
        for e in range(8):
            w.add(random_episode(e, t=12))
    assert len(load_manifest(root).shards) >= 2
    return root


def test_one_footer_check_per_shard_per_open(two_shards: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    n = len(load_manifest(two_shards).shards)
    counts = Counts(monkeypatch)
    ds = open_dataset(two_shards)  # verify="fast": every footer opened and checked once
    assert (counts.footers, counts.opens) == (n, n), counts
    for e in ds.episode_ids:  # the source reads through the readers the check opened
        ds.episode(int(e))
    ds.arrays()
    assert (counts.footers, counts.opens) == (n, n), counts
    counts.reset()
    rows = dlo_data.open_dataset(two_shards, fetch="row_group")
    for e in rows.episode_ids:
        rows.episode(int(e))
    assert (counts.footers, counts.opens) == (n, n), counts
    counts.reset()
    lazy = open_dataset(two_shards, verify="none")  # no open check: the first read opens
    lazy.episode(0)
    assert (counts.footers, counts.opens) == (1, 1), counts


def test_the_column_cache_opens_each_shard_once(two_shards: Path, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    from dlo_data.torch_data.columns import ColumnStore

    n = len(load_manifest(two_shards).shards)
    counts = Counts(monkeypatch)
    for storage in ("memory", "mmap"):
        counts.reset()
        store = ColumnStore(two_shards, storage=storage,  # type: ignore[arg-type]
                            cache_dir=tmp_path / "cache")
        store.arrays()
        assert (counts.footers, counts.opens) == (n, n), (storage, counts)


def test_shard_reader_checks_in_order_and_names_the_rule(two_shards: Path) -> None:
    m = load_manifest(two_shards)
    s = m.shards[0]
    path = two_shards / s.parquet.path
    with ShardReader(path, footer_crc32=s.footer_crc32, name=s.parquet.path) as r:
        assert r.num_rows == s.rows and r.starts[-1] == s.rows
        whole = r.read_groups()
        part = r.read_groups(["episode_id"])
        assert [t.num_rows for t in whole] == [t.num_rows for t in part]
        assert part[0].column_names == ["episode_id"]
    assert s.footer_crc32 is not None
    with pytest.raises(ShardOpenError, match="footer fails its CRC-32") as err:
        ShardReader(path, footer_crc32=s.footer_crc32 ^ 1, name=s.parquet.path)
    assert err.value.rule == "parquet_footer_crc32" and s.parquet.path in str(err.value)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside a row group: the open is fine, the read is not
    path.write_bytes(bytes(data))
    with ShardReader(path, footer_crc32=s.footer_crc32) as r:
        with pytest.raises(DatasetCorruptError, match="CRC-32"):
            r.read_groups()
    path.write_bytes(b"not parquet")
    with pytest.raises(ShardOpenError, match="footer") as err:
        ShardReader(path)
    assert err.value.rule == "parquet_footer"


def _edit(root: Path, edit) -> None:  # noqa: ANN001
    doc = json.loads((root / "manifest.json").read_text())
    edit(doc)
    (root / "manifest.json").write_text(json.dumps(doc))


def test_manifest_answers_splits_and_release(two_shards: Path) -> None:
    m = load_manifest(two_shards)
    assert m.splits == {} and m.split_ids("train") is None and not m.is_release
    assert not is_release_folder(two_shards) and not is_release_folder(two_shards / "nope")

    def splits(doc: dict) -> None:
        doc["splits"] = {"train": {"episodes": [0, 1, 2]}, "test": [3]}
        doc["source"]["release"] = {"splits": {
            "sim": {"test": {"episode_ids": [7]}, "val": {"episode_ids": [4, 5]}},
            "real": {"val": {"episode_ids": [6]}}}}

    _edit(two_shards, splits)
    m = load_manifest(two_shards)
    assert m.splits == {"train": [0, 1, 2], "test": [3], "val": [4, 5, 6]}  # top level wins
    assert m.split_ids("test") == [3] and m.split_ids("nope") is None

    def bad(doc: dict) -> None:
        doc["splits"] = {"train": ["zero"]}

    _edit(two_shards, bad)
    with pytest.raises(DatasetCorruptError, match=r"splits\.train must list integer") as err:
        load_manifest(two_shards).split_ids("train")
    assert "manifest.json" in str(err.value)


def test_a_malformed_split_is_an_error_not_an_empty_manifest(two_shards: Path,
                                                             tmp_path: Path) -> None:
    from dlo_data.torch_data.columns import ColumnStore, split_ids

    _edit(two_shards, lambda d: d.update(splits={"train": [0, 1], "test": [2, "x"]}))
    store = ColumnStore(two_shards, storage="memory")
    assert len(store.select(split="train")) == 2
    with pytest.raises(DloDataError, match=r"splits\.test must list integer"):
        store.select(split="test")
    assert split_ids(store.manifests[0], "train") == [0, 1]
    assert split_ids(store.manifests_raw[0], "train") == [0, 1]  # the JSON dict still works


def test_a_release_is_known_by_its_manifest(tmp_path: Path) -> None:
    root = tmp_path / "rel"
    with DatasetWriter(root, source={"kind": "release", "name": "r", "version": "1",
                                     "release": {"splits": {}}}) as w:
        w.add(random_episode(0, t=4))
    assert load_manifest(root).is_release and is_release_folder(root)
    (root / "manifest.json").write_text("[" * 100_000)  # unreadable: not a release, no crash
    assert not is_release_folder(root)


def test_a_missing_shard_read_without_the_open_checks_is_one_error(two_shards: Path) -> None:
    ds = open_dataset(two_shards, verify="none")
    (two_shards / ds.manifest.shards[0].parquet.path).unlink()
    with pytest.raises(ShardOpenError, match="cannot read the shard"):
        ds.episode(int(ds.episode_ids[0]))


def test_iter_blocks_decodes_only_the_columns_asked_yet_checks_every_byte(two_shards: Path
                                                                          ) -> None:
    """`Dataset.iter_blocks(columns=)`: a Block's own columns plus the ones named (those the
    shard has), the same arrays as a full decode; the row group's CRC-32 still covers the
    columns left undecoded, so a flipped byte in a string column is found either way."""
    from dlo_data.store.sources import BLOCK_COLUMNS

    ds = open_dataset(two_shards)
    full = list(ds.iter_blocks(0))
    some = list(ds.iter_blocks(0, columns=["settle_time", "a_column_written_later"]))
    bare = list(ds.iter_blocks(0, columns=[]))
    assert "source" in full[0].table.column_names
    assert set(some[0].table.column_names) == {*BLOCK_COLUMNS, "settle_time"}
    assert set(bare[0].table.column_names) == set(BLOCK_COLUMNS)
    for a, b in zip(full, bare, strict=True):
        assert a.first_row == b.first_row
        for f in ("states", "episode_id", "step", "active", "index", "delta"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))

    path = ds.shard_path(0)
    md = pq.read_metadata(path)
    (chunk,) = [md.row_group(0).column(j) for j in range(md.num_columns)
                if md.row_group(0).column(j).path_in_schema == "source"]
    raw = bytearray(path.read_bytes())
    raw[chunk.data_page_offset + chunk.total_compressed_size // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    for columns in (None, []):
        with pytest.raises(DatasetCorruptError, match="(?i)crc"):
            list(open_dataset(two_shards).iter_blocks(0, columns=columns))
