"""Hugging Face `datasets` view of the shards: one row per step, same columns as the schema.

States keep the stored flat layout, `List(float32, length=210)`: it reads 20x faster through
`with_format("torch")` than HF's `Array2D` (0.048 s vs 0.97 s per 4,096 rows; docs/findings.md,
'State column layout'); reshape to (70, 3) after loading (`hf_transition_batch` shows how).
`datasets` is an optional extra and is imported only here.
"""

from __future__ import annotations

import os
from typing import Any

from dlo_data.errors import MissingDependencyError
from dlo_data.opener import open_dataset
from dlo_data.schema import current_schema
from dlo_data.store.arrow_table import ACTION_COLUMNS


def _datasets() -> Any:
    try:
        import datasets
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise MissingDependencyError("Hugging Face support needs the 'hf' extra "
                                     "(pip install 'dlo-data[hf]')") from exc
    return datasets


def _shards(path: str | os.PathLike[str], config: str | None, split: str | None) -> list[Any]:
    """The shard entries one HF view reads, in the order `datasets` reads their files.

    Without `config`/`split`: every shard in id order. With them (a release only): the files of
    that config and split, as `load_dataset(REL, config, split=split)` loads them.
    """
    from dlo_data.errors import DloDataError

    ds = open_dataset(path)
    shards = sorted(ds.manifest.shards, key=lambda s: s.id)
    if config is None and split is None:
        return shards
    from dlo_data.release.block import release_block

    splits = release_block(ds.manifest, file=str(ds.root / "manifest.json"))["splits"]
    configs = [config] if config is not None else list(splits)
    picked: list[str] = []
    for c in configs:
        if c not in splits:
            raise DloDataError(f"release has no config {c!r} (it has {', '.join(splits)})",
                               file=str(ds.root))
        names = [split] if split is not None else list(splits[c])
        for sp in names:
            if sp not in splits[c]:
                raise DloDataError(f"config {c!r} has no split {sp!r} (it has "
                                   f"{', '.join(splits[c])})", file=str(ds.root))
            picked += sorted(splits[c][sp]["files"])
    by_path = {s.parquet.path: s for s in shards}
    return [by_path[f] for f in picked]


def parquet_files(path: str | os.PathLike[str], *, config: str | None = None,
                  split: str | None = None) -> list[str]:
    """The committed Parquet shards of a dataset folder, in shard order (manifest, not glob).

    For a release, `config` and/or `split` narrow it to what `load_dataset(REL, config,
    split=split)` reads.
    """
    ds = open_dataset(path)
    return [str(ds.shard_path(s.id)) for s in _shards(path, config, split)]


def hf_features(*, release: bool = False) -> Any:
    """`datasets.Features` matching schemas/transition-v1.json (fixed-length lists, no Array2D).

    `release=True` adds the release's `has_action` column (dlo_data/release/rows.py).
    """
    d = _datasets()
    kinds = {"int64": "int64", "int32": "int32", "int16": "int16", "float32": "float32",
             "float64": "float64", "bool": "bool", "string": "string"}
    feats = {}
    for f in current_schema().fields:
        v = d.Value(kinds[f.type])
        feats[f.name] = d.List(v, length=f.size) if f.shape else v
    if release:
        from dlo_data.release.rows import HAS_ACTION

        feats[HAS_ACTION] = d.Value("bool")
    return d.Features(feats)


def load_hf_dataset(
    path: str | os.PathLike[str],
    *,
    config: str | None = None,
    split: str | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    columns: list[str] | None = None,
) -> Any:
    """`datasets.load_dataset("parquet", ...)` over the shards with our `Features`.

    `config` / `split` pick one part of a release (see `parquet_files`).
    """
    import pyarrow.parquet as pq

    d = _datasets()
    files = parquet_files(path, config=config, split=split)
    from dlo_data.release.rows import HAS_ACTION

    feats = hf_features(release=bool(files) and HAS_ACTION in pq.read_schema(files[0]).names)
    if columns is not None:
        feats = d.Features({k: feats[k] for k in columns})
    return d.load_dataset(
        "parquet", data_files=files, split="train", features=feats,
        cache_dir=str(cache_dir) if cache_dir is not None else None, columns=columns,
    )


def hf_transition_rows(path: str | os.PathLike[str], *, config: str | None = None,
                       split: str | None = None) -> Any:
    """Row numbers (of the HF dataset) of every s_t that starts a transition, in row order.

    Without `config`/`split` the rows count over every shard (`load_hf_dataset(path)`); with
    them, over one part of a release, as `load_dataset(REL, config, split=split)` numbers it.
    """
    import numpy as np

    m = open_dataset(path).manifest
    starts, acc = {}, 0
    for s in _shards(path, config, split):
        starts[s.id] = acc
        acc += s.rows
    keep = [k for k, s in enumerate(m.episodes.shard) if s in starts]
    first = np.asarray([starts[m.episodes.shard[k]] + m.episodes.row[k] for k in keep],
                       dtype=np.int64)
    n = np.asarray([m.episodes.rows[k] for k in keep], dtype=np.int64) - 1
    order = np.argsort(first)
    first, n = first[order], n[order]
    return np.concatenate([np.arange(f, f + k) for f, k in zip(first, n)]) if len(n) else (
        np.zeros(0, np.int64))


def hf_transition_batch(hf_torch: Any, rows: Any) -> dict[str, Any]:
    """(s_t, u_t, s_t+1) for HF rows `rows` from a `with_format("torch")` dataset: 2 reads."""
    import numpy as np
    import torch

    rows = np.asarray(rows, dtype=np.int64)
    cols = ["episode_id", "step", "state", *ACTION_COLUMNS]
    cur = hf_torch.select_columns(cols)[rows.tolist()]
    nxt = hf_torch.select_columns(["state"])[(rows + 1).tolist()]
    n = current_schema().n_segments
    return {
        "state": cur["state"].reshape(-1, n, 3),
        "next_state": nxt["state"].reshape(-1, n, 3),
        "active": torch.stack([cur["left_active"], cur["right_active"]], 1),
        "index": torch.stack([cur["left_index"], cur["right_index"]], 1).long(),
        "delta": torch.stack([cur["left_delta"], cur["right_delta"]], 1),
        "episode_id": cur["episode_id"],
        "step": cur["step"].long(),
    }


__all__ = ["hf_features", "hf_transition_batch", "hf_transition_rows", "load_hf_dataset",
           "parquet_files"]
