"""A column added to the schema (issue 32): one schema entry plus one codec line (its shape in
`records.DIAGNOSTIC_SHAPES`), and it flows through write, validate, read, the torch column
cache and the loaders' batches, the MCAP twin (`/rope/columns`, decoded with the official
`mcap` reader and `mcap_protobuf`) and HF `datasets`, with no other code touched."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dlo_data import DatasetWriter, open_dataset, records, schema
from dlo_data.schema import FieldSpec
from dlo_data.synthetic import random_episode

NAME = "rope_tension"
T = 9
# The flow is run for a float vector and a bool vector column: `Value` bits are packed in Arrow,
# so a bool vector has no zero-copy view and takes its own branch in every layer.
TENSION = FieldSpec(name=NAME, type="float32", shape=(2,), scope="diagnostic", unit="N",
                    description="tension at the two grasped segments (a test column)")
SLIPPED = FieldSpec(name="hand_slipped", type="bool", shape=(2,), scope="diagnostic", unit=None,
                    description="per hand: the grasp slipped during the transition (a test column)")


def _add_column(monkeypatch: pytest.MonkeyPatch, spec: FieldSpec = TENSION) -> FieldSpec:
    """The schema with one more diagnostic column, as `schemas/transition-v1.json` would list
    it, and its one codec line."""
    base = schema.load_schema(schema.SCHEMA_MAJOR)
    patched = replace(base, fields=(*base.fields, spec))  # 1. the schema entry
    monkeypatch.setattr(schema, "load_schema", lambda major=schema.SCHEMA_MAJOR: patched)
    monkeypatch.setitem(records.DIAGNOSTIC_SHAPES, spec.name, spec.shape)  # 2. the codec line
    return spec


@pytest.fixture
def tension_column(monkeypatch: pytest.MonkeyPatch) -> FieldSpec:
    return _add_column(monkeypatch)


@pytest.fixture(params=[TENSION, SLIPPED], ids=["float32", "bool"])
def new_column(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> FieldSpec:
    return _add_column(monkeypatch, request.param)


def _episodes(spec: FieldSpec = TENSION) -> list[records.EpisodeRecord]:
    out = []
    for e in range(4):
        rec = random_episode(e, t=T)
        rng = np.random.default_rng(e)
        if spec.type == "bool":
            v = rng.random((T, *spec.shape)) < 0.5
            v[0], v[1] = True, False  # both values in every episode
        else:
            v = rng.uniform(0, 5, (T, *spec.shape)).astype(np.float32)
            v[1] = np.nan  # not applicable (an idle hand): a vector column stores zeros
        rec.diagnostics[spec.name] = v
        out.append(rec)
    return out


def _stored(v: np.ndarray) -> np.ndarray:
    """What a vector diagnostic reads back as: not applicable (NaN) is zeros (arrow_table.py
    writes fixed-size lists without nulls, for older pyarrow); bools as written."""
    return np.where(np.isnan(v), 0, v) if v.dtype.kind == "f" else v


def test_a_new_column_flows_through_write_read_torch_and_hf(new_column: FieldSpec,
                                                            tmp_path: Path) -> None:
    from dlo_data.validate import validate_dataset

    spec, name = new_column, new_column.name
    dtype = np.dtype(np.float32 if spec.type == "float32" else np.bool_)
    root = tmp_path / "ds"
    eps = _episodes(spec)
    with DatasetWriter(root, source={"kind": "test"}, target_shard_bytes=20_000) as w:
        for rec in eps:
            w.add(rec)
    report = validate_dataset(root)  # the footer, column and type rules, and the MCAP twin
    assert report.ok, [str(v) for v in report.errors]

    # read: the store's reader hands it out with the other diagnostics
    ds = open_dataset(root)
    assert len(ds.manifest.shards) >= 2
    for rec in eps:
        got = ds.episode(rec.episode_id).diagnostics[name][:T]
        assert got.dtype == dtype
        np.testing.assert_array_equal(got, _stored(rec.diagnostics[name]))
    from dlo_data.store.shard_reader import ShardReader

    with ShardReader(ds.shard_path(0)) as reader:  # the schema's facts ride in the file
        meta = reader.file.schema_arrow.field(name).metadata or {}
        assert meta.get(b"unit") == (spec.unit.encode() if spec.unit else None)

    # torch: the column cache lays it out from the schema entry (its dtype, (2,) per row)
    from dlo_data.torch_data import ColumnStore

    store = ColumnStore(root, cache_dir=tmp_path / "cache", columns=[name])
    arr = store.arrays()[name]
    assert arr.shape == (store.n_rows, 2) and arr.dtype == dtype
    meta = store.arrays()["meta"]
    for rec in eps:
        rows = np.flatnonzero(meta[:, 0] == rec.episode_id)
        np.testing.assert_array_equal(arr[rows[:T]], _stored(rec.diagnostics[name]))
        assert not arr[rows[T]].any()  # the last row has no transition: zeros
    plain = ColumnStore(root, cache_dir=tmp_path / "cache")
    assert name not in plain.arrays() and plain.key != store.key  # the default cache unchanged

    _in_torch_batches(root, tmp_path / "cache", eps, spec)
    _in_the_mcap_twin(root, eps, spec)

    # HF datasets: features from the schema, so the column is there, typed
    pytest.importorskip("datasets")
    from dlo_data.torch_data.hf import hf_features, load_hf_dataset

    assert hf_features()[name].feature.dtype == spec.type
    hf = load_hf_dataset(root, cache_dir=tmp_path / "hf")
    for e, t in ((0, 0), (1, 1), (2, T - 1)):
        (row,) = hf.filter(lambda r, e=e, t=t: r["episode_id"] == e and r["step"] == t)
        assert row[name] == pytest.approx(_stored(eps[e].diagnostics[name])[t].tolist())
        assert all(type(v) is type(dtype.type(0).item()) for v in row[name])


def _in_torch_batches(root: Path, cache: Path, eps: list[records.EpisodeRecord],
                      spec: FieldSpec) -> None:
    """The loaders hand the column out beside the action of the same transition: (B, 2) in a
    transition batch, (B, k, 2) in windows, (E, T, 2) in episodes; one item the same."""
    import torch

    from dlo_data.torch_data import EpisodeDataset, TransitionDataset, WindowDataset, make_loader

    name = spec.name
    want = torch.float32 if spec.type == "float32" else torch.bool
    by_id = {rec.episode_id: _stored(rec.diagnostics[name]) for rec in eps}
    ds = TransitionDataset(root, cache_dir=cache, columns=[name])
    batch = ds[np.arange(len(ds))]
    assert batch[name].shape == (len(ds), 2) and batch[name].dtype == want
    for e, t, v in zip(batch["episode_id"].tolist(), batch["step"].tolist(), batch[name]):
        np.testing.assert_array_equal(v.numpy(), by_id[e][t])
    item = ds[5]
    assert item[name].dtype == want
    np.testing.assert_array_equal(item[name].numpy(), by_id[int(item["episode_id"])][
        int(item["step"])])
    (first,) = [b for b, _ in zip(make_loader(ds, 4, seed=1), range(1))]
    assert first[name].shape == (4, 2) and first[name].dtype == want
    assert name not in TransitionDataset(root, cache_dir=cache)[0]  # only when asked

    win = WindowDataset(root, 3, cache_dir=cache, columns=[name])
    wb = win[np.arange(len(win))]
    assert wb[name].shape == (len(win), 3, 2) and wb[name].dtype == want
    for e, t, v in zip(wb["episode_id"].tolist(), wb["step"].tolist(), wb[name]):
        np.testing.assert_array_equal(v.numpy(), by_id[e][t:t + 3])

    epi = EpisodeDataset(root, cache_dir=cache, columns=[name])
    eb = epi[np.arange(len(epi))]
    assert eb[name].shape == (len(eps), T, 2) and eb[name].dtype == want
    for e, v in zip(eb["episode_id"].tolist(), eb[name]):
        np.testing.assert_array_equal(v.numpy(), by_id[e])


def _in_the_mcap_twin(root: Path, eps: list[records.EpisodeRecord], spec: FieldSpec) -> None:
    """Every MCAP shard carries the column in `/rope/columns`, typed from its schema entry
    (`repeated float` / `repeated bool`), decoded from the file alone by the official reader;
    and it agrees with the Parquet rows (`mcap_columns.column_disagreements`, validate's
    check)."""
    pytest.importorskip("mcap_protobuf")
    import pyarrow as pa
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from dlo_data.store import mcap_columns as MC
    from dlo_data.store.shard_reader import ShardReader

    name, proto = spec.name, {"float32": "float", "bool": "bool"}[spec.type]
    dtype = np.float32 if spec.type == "float32" else np.bool_
    by_id = {rec.episode_id: _stored(rec.diagnostics[name]) for rec in eps}
    m = open_dataset(root).manifest
    seen = 0
    for s in m.shards:
        assert s.mcap is not None
        with open(root / s.mcap.path, "rb") as f:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            for _schema, _ch, _msg, dec in reader.iter_decoded_messages(topics=[MC.TOPIC]):
                field = dec.DESCRIPTOR.fields_by_name[name]
                assert field.is_repeated and field.type == getattr(field, f"TYPE_{proto.upper()}")
                want = by_id[dec.episode_id][dec.step] if dec.step < T else np.zeros(2, dtype)
                np.testing.assert_array_equal(np.array(getattr(dec, name), dtype), want)
                seen += 1
        with ShardReader(root / s.parquet.path) as pf:
            table = pa.concat_tables(pf.read_groups(None))
        assert MC.column_disagreements(root / s.mcap.path, table) == []
    assert seen == sum(rec.states.shape[0] for rec in eps)
    assert f"repeated {proto} {name} = " in MC.proto_text()


def test_the_column_cache_refuses_a_column_it_cannot_lay_out(tmp_path: Path) -> None:
    from dlo_data.errors import DloDataError
    from dlo_data.torch_data import ColumnStore

    root = tmp_path / "ds"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        w.add(random_episode(0, t=4))
    for bad, why in (("tension", "is not a column of schema"), ("state", "always in the cache"),
                     ("source", "is string: no numeric array layout")):
        with pytest.raises(DloDataError, match=why):
            ColumnStore(root, cache_dir=tmp_path / "c", columns=[bad])


def test_shards_written_before_the_column_read_it_as_not_known(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    """A folder written before the column existed still opens under the new schema; the column
    cache fills the column with NaN (unknown), the reader leaves it out of `diagnostics`."""
    from dlo_data.torch_data import ColumnStore

    root = tmp_path / "old"
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for e in range(2):
            w.add(random_episode(e, t=T))
    _add_column(monkeypatch)  # then the schema grows
    assert NAME not in open_dataset(root).episode(0).diagnostics
    arr = ColumnStore(root, cache_dir=tmp_path / "cache", columns=[NAME]).arrays()[NAME]
    assert arr.shape == (2 * (T + 1), 2) and np.isnan(arr).all()


def test_validate_finds_a_twin_whose_column_differs(tension_column: FieldSpec,
                                                    tmp_path: Path) -> None:
    """`dlo-data validate` compares `/rope/columns` with the Parquet rows: a twin rewritten
    with one value of the new column changed is an `mcap_agreement` violation naming it."""
    import pyarrow as pa

    from dlo_data.store.arrow_table import records_to_table
    from dlo_data.store.mcap_shard import write_mcap_shard
    from dlo_data.validate import validate_dataset

    root = tmp_path / "ds"
    eps = _episodes()[:2]
    with DatasetWriter(root, source={"kind": "test"}) as w:
        for rec in eps:
            w.add(rec)
    assert validate_dataset(root).ok
    table = records_to_table(eps)
    values = table.column(NAME).to_pylist()
    values[3] = [99.0, 99.0]  # episode 0, step 3
    bad = table.set_column(table.schema.get_field_index(NAME), NAME,
                           pa.array(values, table.schema.field(NAME).type))
    shard = open_dataset(root).manifest.shards[0]
    write_mcap_shard(eps, root / shard.mcap.path, table=bad)
    found = [v for v in validate_dataset(root).errors if v.rule == "mcap_agreement"]
    assert [(NAME in v.message, v.episode, v.step) for v in found] == [(True, 0, 3)]
