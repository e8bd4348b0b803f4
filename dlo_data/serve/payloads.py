"""JSON shapes the API returns, built from the manifest and the reader (no HTTP here)."""

from __future__ import annotations

import base64
from collections import Counter
from typing import Any

import numpy as np

from dlo_data.errors import DatasetCorruptError
from dlo_data.stats import StatsAccumulator
from dlo_data.store.manifest import Manifest
from dlo_data.store.reader import Episode

HIST_BINS = 64


def dataset_summary(ds_id: str, m: Manifest) -> dict[str, Any]:
    return {
        "id": ds_id,
        "schema_version": m.schema_version,
        "recipe": m.recipe_or_kind,
        "episodes": m.n_episodes,
        "transitions": m.n_transitions,
        "shards": len(m.shards),
        "parquet_bytes": sum(s.parquet.bytes for s in m.shards),
        "sources": dict(Counter(m.episodes.source)),
        "ropes": dict(Counter(m.episodes.rope_id)),
        "updated": m.updated,
        "url": f"/d/{ds_id}",
    }


def episode_list(m: Manifest, *, source: str | None, rope: str | None, recipe: str | None,
                 offset: int, limit: int) -> dict[str, Any]:
    """The manifest's episode index, filtered and paged; facets count the whole dataset."""
    idx = m.episodes
    rows = [
        i for i in range(len(idx))
        if (source is None or idx.source[i] == source)
        and (rope is None or idx.rope_id[i] == rope)
        and (recipe is None or idx.recipe_id[i] == recipe)
    ]
    page = rows[offset: offset + limit]
    return {
        "total": len(rows),
        "offset": offset,
        "limit": limit,
        "facets": {"source": dict(Counter(idx.source)), "rope": dict(Counter(idx.rope_id))},
        "episodes": [
            {"id": idx.id[i], "shard": idx.shard[i], "transitions": idx.rows[i] - 1,
             "source": idx.source[i], "rope_id": idx.rope_id[i], "recipe_id": idx.recipe_id[i]}
            for i in page
        ],
    }


def _array(a: np.ndarray, encoding: str) -> Any:
    if encoding == "base64":
        c = np.ascontiguousarray(a)
        if c.dtype == np.bool_:
            c = c.astype(np.uint8)
        c = c.astype(c.dtype.newbyteorder("<"), copy=False)
        return {"dtype": c.dtype.name, "shape": list(c.shape),
                "data": base64.b64encode(c.tobytes()).decode()}
    return a.tolist()


def check_finite(ds_id: str, ep: Episode) -> None:
    """Refuse an episode holding NaN or inf (a damaged shard): JSON has no such numbers, and
    a client must never receive them as data. The error names the episode, array and step."""
    for name in ("states", "delta", "timestamps"):
        a = np.asarray(getattr(ep, name))
        if a.dtype.kind != "f":
            continue
        bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1) if a.ndim > 1 else ~np.isfinite(a)
        if bad.any():
            raise DatasetCorruptError(
                f"{name} holds NaN or inf (the shard is damaged; run dlo-data validate)",
                file=ds_id, episode=ep.episode_id, step=int(np.flatnonzero(bad)[0]))


def episode_payload(ds_id: str, ep: Episode, encoding: str) -> dict[str, Any]:
    """One episode; `encoding="base64"` sends arrays as little-endian bytes (exact, compact)."""
    check_finite(ds_id, ep)
    return {
        "dataset": ds_id,
        "id": ep.episode_id,
        "source": ep.source,
        "rope_id": ep.rope_id,
        "recipe_id": ep.recipe_id,
        "transitions": ep.n_transitions,
        "encoding": encoding,
        "timestamps": _array(np.asarray(ep.timestamps), encoding),
        "states": _array(np.asarray(ep.states), encoding),
        "active": _array(np.asarray(ep.active), encoding),
        "index": _array(np.asarray(ep.index), encoding),
        "delta": _array(np.asarray(ep.delta), encoding),
        "meta": ep.meta,
    }


def _rebin(hist: np.ndarray, lo: float, hi: float, bins: int = HIST_BINS) -> dict[str, Any]:
    h = np.asarray(hist, dtype=np.int64)
    f = max(1, len(h) // bins)
    h = h[: len(h) // f * f].reshape(-1, f).sum(axis=1)
    edges = np.linspace(lo, hi, len(h) + 1)
    nz = np.flatnonzero(h)
    if len(nz):
        a, b = int(nz[0]), int(nz[-1]) + 1
        h, edges = h[a:b], edges[a: b + 1]
    return {"edges": edges.tolist(), "counts": h.tolist()}


def stats_payload(ds_id: str, m: Manifest) -> dict[str, Any]:
    """Action split, grasp-index histogram and delta histograms (in mm) for the viewer."""
    acc = StatsAccumulator.from_dict(m.stats)
    out: dict[str, Any] = {
        "dataset": ds_id,
        "episodes": m.n_episodes,
        "transitions": m.n_transitions,
        "action_split": dict(acc.split),
        "grasp_index_hist": acc.grasp_index_hist.tolist(),
        "delta_magnitude_mm": None,
        "delta_mm": None,
    }
    mag = acc.fields.get("delta_magnitude")
    if mag is not None and mag.count:
        r = _rebin(mag.hist[0], mag.lo * 1000, mag.hi * 1000)
        out["delta_magnitude_mm"] = {**r, "mean": float(mag.mean[0]) * 1000,
                                     "min": float(mag.minimum[0]) * 1000,
                                     "max": float(mag.maximum[0]) * 1000}
    d = acc.fields.get("delta")
    if d is not None and d.count:
        out["delta_mm"] = {axis: _rebin(d.hist[k], d.lo * 1000, d.hi * 1000)
                           for k, axis in enumerate(("dx", "dy"))}
    return out
