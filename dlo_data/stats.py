"""Dataset statistics (on demand, from a folder or a release) and the normaliser built on them.

The accumulators (`Moments`, `StatsAccumulator`: streaming moments and histograms, merged in
any order) live in `dlo_data.store.statistics`, low enough for the store writer to fold them in
at commit time; this module reads them back for whole datasets and releases. numpy only: no
torch import here.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.release import layout as release_layout
from dlo_data.store.statistics import (
    QUANTILES,
    STD_FLOOR,
    Moments,
    StatsAccumulator,
)

__all__ = [
    "NORMALIZED_KEYS", "QUANTILES", "RELEASE_STATS", "STD_FLOOR", "Moments", "Normalizer",
    "StatsAccumulator", "compute_stats", "dataset_stats", "merged_stats", "training_stats",
]


def compute_stats(path: str | Path) -> StatsAccumulator:
    """Recompute a dataset's statistics from its shards (streaming, one episode at a time).

    Use it for datasets whose manifest has no stats, or to check the stored ones.
    """
    from dlo_data.opener import open_dataset

    ds = open_dataset(path)
    acc = StatsAccumulator()
    for ep in ds.episodes(diagnostics=False):
        acc.add_arrays(np.asarray(ep.states), ep.active, ep.index, ep.delta)
    return acc


RELEASE_STATS = release_layout.STATS  # a release's per-config stats: {"all": {...}, "train": {...}}


def dataset_stats(path: str | Path, *, recompute: bool = False,
                  split: str | None = None) -> StatsAccumulator:
    """Statistics of a dataset folder: the manifest's, or recomputed when absent or asked for.

    `split="train"` on a release reads its train-only statistics (meta/stats.json, merged over
    configs), which is what a normaliser should use so no test data leaks into training.
    """
    import json

    from dlo_data.errors import DatasetCorruptError, DloDataError
    from dlo_data.store.manifest import load_manifest

    root = Path(path)
    if split is not None and not recompute:
        f = root / RELEASE_STATS
        if not f.exists():
            raise DatasetCorruptError(f"no {RELEASE_STATS}: per-split statistics exist only "
                                      "for releases", file=str(root))
        try:
            blocks = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetCorruptError(f"not valid JSON ({exc})", file=str(f)) from exc
        if split not in blocks:
            raise DloDataError(f"--split {split}: this release has no such split; it has "
                               f"{', '.join(sorted(blocks)) or 'none'}", file=str(f))
        block = blocks[split]
        acc = StatsAccumulator()
        for d in block.values():
            acc.merge(StatsAccumulator.from_dict(d))
        return acc
    if not recompute:
        m = load_manifest(root)
        if m.stats and "fields" in m.stats:
            return StatsAccumulator.from_dict(m.stats)
    return compute_stats(root)


def merged_stats(paths: Iterable[str | Path], *, recompute: bool = False,
                 split: str | None = None) -> StatsAccumulator:
    """Statistics of several dataset folders taken together."""
    acc = StatsAccumulator()
    for p in paths:
        acc.merge(dataset_stats(p, recompute=recompute, split=split))
    return acc


def training_stats(paths: Iterable[str | Path]) -> StatsAccumulator:
    """What a normaliser should use: a release's train-only stats, else each folder's own."""
    acc = StatsAccumulator()
    for p in paths:
        train = (Path(p) / RELEASE_STATS).exists()
        acc.merge(dataset_stats(p, split="train" if train else None))
    return acc


# Which statistics field normalises which item key.
NORMALIZED_KEYS = {
    "state": "state",
    "next_state": "state",
    "states": "state",
    "target": "state",
    "delta": "delta",
    "displacement": "displacement",
}


class Normalizer:
    """(x - mean) / std per field, with the guarded std; applies to numpy arrays or torch tensors.

    `mean` and `std` map a field name (`state`, `delta`, `displacement`) to per-dimension vectors
    that broadcast over the last axis. `normalize`/`denormalize` take a batch dict and transform
    the keys in `NORMALIZED_KEYS` they find; `apply`/`invert` do one array.
    """

    def __init__(self, mean: Mapping[str, Any], std: Mapping[str, Any]) -> None:
        self.mean = {k: np.asarray(v, dtype=np.float32) for k, v in mean.items()}
        self.std = {k: np.where(np.asarray(std[k]) >= STD_FLOOR, np.asarray(std[k]), 1.0)
                    .astype(np.float32) for k in mean}
        self._cache: dict[tuple[str, str, str], tuple[Any, Any]] = {}

    @classmethod
    def from_stats(cls, stats: StatsAccumulator | Mapping[str, Any]) -> Normalizer:
        acc = stats if isinstance(stats, StatsAccumulator) else StatsAccumulator.from_dict(stats)
        fields = ("state", "delta", "displacement")
        return cls({k: acc.fields[k].mean for k in fields},
                   {k: acc.fields[k].guarded_std() for k in fields})

    @classmethod
    def from_dataset(cls, *paths: str | Path, recompute: bool = False,
                     split: str | None = None) -> Normalizer:
        """From the folders' stats; `split="train"` uses a release's train-only stats."""
        return cls.from_stats(merged_stats(paths, recompute=recompute, split=split))

    def to_dict(self) -> dict[str, Any]:
        return {"mean": {k: v.tolist() for k, v in self.mean.items()},
                "std": {k: v.tolist() for k, v in self.std.items()}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Normalizer:
        return cls(d["mean"], d["std"])

    def _params(self, field: str, x: Any) -> tuple[Any, Any]:
        if isinstance(x, np.ndarray):
            return self.mean[field], self.std[field]
        key = (field, str(x.device), str(x.dtype))
        if key not in self._cache:
            import torch

            self._cache[key] = (torch.as_tensor(self.mean[field], dtype=x.dtype, device=x.device),
                                torch.as_tensor(self.std[field], dtype=x.dtype, device=x.device))
        return self._cache[key]

    def apply(self, field: str, x: Any) -> Any:
        mean, std = self._params(field, x)
        return (x - mean) / std

    def invert(self, field: str, x: Any) -> Any:
        mean, std = self._params(field, x)
        return x * std + mean

    def normalize(self, batch: dict[str, Any]) -> dict[str, Any]:
        """A new dict with every known key normalised (others passed through)."""
        return {k: self.apply(NORMALIZED_KEYS[k], v) if k in NORMALIZED_KEYS else v
                for k, v in batch.items()}

    def denormalize(self, batch: dict[str, Any]) -> dict[str, Any]:
        return {k: self.invert(NORMALIZED_KEYS[k], v) if k in NORMALIZED_KEYS else v
                for k, v in batch.items()}

    def __getstate__(self) -> dict[str, Any]:
        return {"mean": self.mean, "std": self.std}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.mean, self.std, self._cache = state["mean"], state["std"], {}
