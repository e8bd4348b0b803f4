"""The shard work of `dlo-data upgrade` (dlo_data/commands/upgrade.py): old shards decoded into
records, written again by the store's own writer (row-group checksums, footer CRC, MCAP on the one
timeline), and the rewritten rows compared with the old ones column by column.

It lives in the store because only the store decodes dataset shards (tests/test_read_path.py);
the command owns the checks, the locks and the publish.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pyarrow as pa

    from dlo_data.records import EpisodeRecord
    from dlo_data.store.manifest import Manifest

WHAT = "row-group checksums, footer CRC, MCAP on one timeline"


def _records(table: pa.Table, meta: dict[str, Any]) -> list[EpisodeRecord]:
    """The episodes of one shard's table as records, diagnostics and quality included."""
    import numpy as np

    from dlo_data.store.arrow_table import diagnostics_of, table_to_record

    out = []
    ids = table.column("episode_id").to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], len(ids)]
    for a, b in zip(starts, ends):
        t = table.slice(int(a), int(b - a))
        rec = table_to_record(t)
        for name, v in diagnostics_of(t).items():
            if name.startswith("perception"):
                rec.quality[name] = v
            else:
                rec.diagnostics[name] = v[:-1]
        rec.meta = dict(meta.get(str(rec.episode_id), {}))
        out.append(rec)
    return out


def _idle_values_normalised(a: pa.ChunkedArray, b: pa.ChunkedArray) -> int | None:
    """How many rows of a float diagnostic held NaN in `a` (the old idle-hand convention) and
    hold the current one in `b` (schemas/transition-v1.json: a vector (0, 0, 0), a scalar
    null), every other row equal; None when they differ otherwise."""
    import numpy as np
    import pyarrow as pa

    if a.type != b.type:
        return None
    if pa.types.is_fixed_size_list(a.type) and pa.types.is_floating(a.type.value_type):
        x = np.asarray(a.combine_chunks().flatten()).reshape(len(a), -1)
        y = np.asarray(b.combine_chunks().flatten()).reshape(len(b), -1)
        idle = np.isnan(x).all(axis=1) & (y == 0).all(axis=1)
        same = np.array_equal(x[~idle], y[~idle], equal_nan=True)
    elif pa.types.is_floating(a.type):
        x = a.to_numpy(zero_copy_only=False)  # nulls as NaN
        y = b.to_numpy(zero_copy_only=False)
        y_null = np.asarray(b.is_null().to_numpy(zero_copy_only=False), dtype=bool)
        a_null = np.asarray(a.is_null().to_numpy(zero_copy_only=False), dtype=bool)
        idle = np.isnan(x) & ~a_null & y_null
        same = (np.array_equal(a_null[~idle], y_null[~idle])
                and np.array_equal(x[~idle], y[~idle], equal_nan=True))
    else:
        return None
    return int(idle.sum()) if same else None


def same_rows(old_path: Path, new_path: Path) -> tuple[str, int]:
    """('', n) when the new shard holds the old one's rows (every column, nulls included, in
    episode and step order; n idle-hand values NaN -> the current convention), else the
    first difference."""
    import pyarrow.parquet as pq

    from dlo_data.records import DIAGNOSTIC_SHAPES

    old, new = pq.read_table(old_path), pq.read_table(new_path)
    keys = [("episode_id", "ascending"), ("step", "ascending")]
    old, new = old.sort_by(keys), new.sort_by(keys)
    if old.num_rows != new.num_rows:
        return f"{old.num_rows} rows became {new.num_rows}", 0
    normalised = 0
    for name in old.column_names:
        if name not in new.column_names:
            return f"column {name} would be dropped", 0
        a, b = old.column(name), new.column(name)
        if a.type == b.type and a.equals(b):
            continue
        n = _idle_values_normalised(a, b) if name in DIAGNOSTIC_SHAPES else None
        if n is None:
            return f"column {name} would change", 0
        normalised += n
    for name in set(new.column_names) - set(old.column_names):
        if new.column(name).null_count != new.num_rows:
            return f"new column {name} would hold values", 0
    return "", normalised


def rewrite_shards(src: Path, work: Path, m: Manifest) -> int:
    """Write the episodes of manifest `m` (of `src`) into `work`, one new shard per old one
    (same episodes, in the same order); returns the number of shards."""
    import copy

    import pyarrow.parquet as pq

    from dlo_data import __version__
    from dlo_data.store.writer import DatasetWriter

    mcap = any(s.mcap is not None for s in m.shards)
    with DatasetWriter(work, producer=m.producer, source=m.source, rules=m.action_rules,
                       target_shard_bytes=1 << 62, commit_interval_s=float("inf"),
                       write_mcap=mcap, checksums=True) as w:
        man = w.manifest  # provenance as it was: what made the data, not what rewrote it
        man.producer, man.rules = copy.deepcopy(m.producer), copy.deepcopy(m.rules)
        man.created = m.created or man.created
        man.events, man.extra = copy.deepcopy(m.events), copy.deepcopy(m.extra)
        w.record_event("upgraded", detail={
            "by": f"dlo-data {__version__}",
            "at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "what": WHAT})
        for s in m.shards:
            for rec in _records(pq.read_table(src / s.parquet.path), m.episode_meta):
                w.add(rec)
            w.commit()
        man.episode_meta = copy.deepcopy(m.episode_meta)  # saved by close()
    return len(m.shards)
