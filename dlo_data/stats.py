"""Streaming dataset statistics, computed at write time and stored in the manifest.

Moments are kept as float64 (count, sum, sum of squares, min, max) so shards merge exactly in any
order; quantiles come from fixed-range histograms. A zero-variance dimension gets a guarded std
(never 0, never NaN), so normalisation cannot blow up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dlo_data.records import EpisodeRecord

STD_FLOOR = 1e-6  # metres: below this a dimension is treated as constant
_HIST_BINS = 256
_RANGES = {  # histogram ranges per field, in the field's units
    "state": (-2.0, 2.0),
    "delta": (-0.05, 0.05),
    "delta_magnitude": (0.0, 0.05),
    "displacement": (-0.2, 0.2),
}


@dataclass
class Moments:
    """Per-dimension running moments plus a histogram for quantiles."""

    count: int
    total: np.ndarray
    total_sq: np.ndarray
    minimum: np.ndarray
    maximum: np.ndarray
    hist: np.ndarray
    lo: float
    hi: float

    @classmethod
    def empty(cls, dims: int, lo: float, hi: float) -> Moments:
        return cls(0, np.zeros(dims), np.zeros(dims), np.full(dims, np.inf),
                   np.full(dims, -np.inf), np.zeros(_HIST_BINS, dtype=np.int64), lo, hi)

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.total.shape[0])
        if x.size == 0:
            return
        self.count += x.shape[0]
        self.total += x.sum(axis=0)
        self.total_sq += np.square(x).sum(axis=0)
        self.minimum = np.minimum(self.minimum, x.min(axis=0))
        self.maximum = np.maximum(self.maximum, x.max(axis=0))
        h, _ = np.histogram(np.clip(x, self.lo, self.hi), bins=_HIST_BINS, range=(self.lo, self.hi))
        self.hist += h

    @property
    def mean(self) -> np.ndarray:
        return self.total / max(self.count, 1)

    @property
    def std(self) -> np.ndarray:
        var = self.total_sq / max(self.count, 1) - np.square(self.mean)
        return np.sqrt(np.maximum(var, 0.0))

    def guarded_std(self) -> np.ndarray:
        return np.maximum(self.std, STD_FLOOR)

    def quantiles(self, qs: tuple[float, ...] = (0.01, 0.05, 0.5, 0.95, 0.99)) -> dict[str, float]:
        if self.hist.sum() == 0:
            return {}
        cdf = np.cumsum(self.hist) / self.hist.sum()
        edges = np.linspace(self.lo, self.hi, _HIST_BINS + 1)
        return {f"q{int(q * 100):02d}": float(edges[1:][np.searchsorted(cdf, q)]) for q in qs}

    def to_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "mean": self.mean.tolist(),
            "std": self.guarded_std().tolist(),
            "min": self.minimum.tolist() if self.count else [],
            "max": self.maximum.tolist() if self.count else [],
            "quantiles": self.quantiles(),
            "_sum": self.total.tolist(),
            "_sumsq": self.total_sq.tolist(),
            "_hist": self.hist.tolist(),
            "_range": [self.lo, self.hi],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Moments:
        dims = len(d["_sum"])
        m = cls.empty(dims, *d["_range"])
        m.count = int(d["count"])
        m.total = np.asarray(d["_sum"], dtype=np.float64)
        m.total_sq = np.asarray(d["_sumsq"], dtype=np.float64)
        if m.count:
            m.minimum = np.asarray(d["min"], dtype=np.float64)
            m.maximum = np.asarray(d["max"], dtype=np.float64)
        m.hist = np.asarray(d["_hist"], dtype=np.int64)
        return m


class StatsAccumulator:
    """Everything `info`, normalisers and dataset cards need, merged episode by episode."""

    def __init__(self) -> None:
        self.episodes = 0
        self.transitions = 0
        self.split = {"left": 0, "right": 0, "both": 0}
        self.grasp_index_hist = np.zeros(70, dtype=np.int64)
        self.fields = {
            "state": Moments.empty(3, *_RANGES["state"]),
            "delta": Moments.empty(2, *_RANGES["delta"]),
            "delta_magnitude": Moments.empty(1, *_RANGES["delta_magnitude"]),
            "displacement": Moments.empty(3, *_RANGES["displacement"]),
        }

    def add_record(self, rec: EpisodeRecord) -> None:
        self.episodes += 1
        self.transitions += rec.n_transitions
        a = rec.active
        self.split["left"] += int((a[:, 0] & ~a[:, 1]).sum())
        self.split["right"] += int((~a[:, 0] & a[:, 1]).sum())
        self.split["both"] += int((a[:, 0] & a[:, 1]).sum())
        idx = rec.index[a].astype(np.int64)
        n = self.grasp_index_hist.shape[0]
        self.grasp_index_hist += np.bincount(idx[(idx >= 0) & (idx < n)], minlength=n)
        self.fields["state"].add(rec.states.reshape(-1, 3))
        deltas = rec.delta[a]
        self.fields["delta"].add(deltas)
        self.fields["delta_magnitude"].add(np.linalg.norm(deltas, axis=-1)[:, None])
        self.fields["displacement"].add(np.diff(rec.states, axis=0).reshape(-1, 3))

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "transitions": self.transitions,
            "action_split": dict(self.split),
            "grasp_index_hist": self.grasp_index_hist.tolist(),
            "fields": {k: v.to_dict() for k, v in self.fields.items()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> StatsAccumulator:
        acc = cls()
        if not d or "fields" not in d:
            return acc
        acc.episodes = int(d["episodes"])
        acc.transitions = int(d["transitions"])
        acc.split = dict(d["action_split"])
        acc.grasp_index_hist = np.asarray(d["grasp_index_hist"], dtype=np.int64)
        acc.fields = {k: Moments.from_dict(v) for k, v in d["fields"].items()}
        return acc
