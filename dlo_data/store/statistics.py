"""Streaming statistics accumulators: what the store writer folds in as it commits episodes.

They live in the store (not in `dlo_data.stats`, which reads whole datasets and builds the
normaliser above the store) so that the writer imports nothing from above it.

Moments are kept per dimension as (count, mean, M2) in float64 and merged with Chan's parallel
update, so shards combine in any order without the cancellation of sum-of-squares; per-dimension
fixed-range histograms give quantiles (linearly interpolated within a bin). A zero-variance
dimension (e.g. z of a simulated rope resting on the table) gets a guarded std of 1: the
normaliser then only centres it, instead of dividing noise by ~0 and producing huge values or NaN.

Fields: `state` (x, y, z pooled over segments), `delta` (dx, dy of active hands),
`delta_magnitude`, `displacement` (s_t+1 - s_t per segment). numpy only: no torch import here.
"""

from __future__ import annotations

import base64
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dlo_data.records import EpisodeRecord

STD_FLOOR = 1e-6  # below this std a dimension is treated as constant (units of the field)
_HIST_BINS = 1024
_RANGES = {  # histogram ranges per field, in the field's units
    "state": (-2.0, 2.0),
    "delta": (-0.05, 0.05),
    "delta_magnitude": (0.0, 0.05),
    "displacement": (-0.2, 0.2),
}
_DIMS = {"state": 3, "delta": 2, "delta_magnitude": 1, "displacement": 3}
QUANTILES = (0.01, 0.05, 0.5, 0.95, 0.99)


def _qname(q: float) -> str:
    return f"q{round(q * 100):02d}"


def _encode_hist(hist: np.ndarray) -> dict[str, Any]:
    """Histograms as zlib + base64 text: ~9,000 counts would be ~9,000 manifest lines as a list."""
    raw = np.ascontiguousarray(hist, dtype="<i8")
    return {"shape": list(raw.shape), "zlib_b64": base64.b64encode(zlib.compress(raw.tobytes(), 6))
            .decode("ascii")}


def _decode_hist(h: Any) -> np.ndarray:
    if isinstance(h, Mapping):
        raw = zlib.decompress(base64.b64decode(h["zlib_b64"]))
        return np.frombuffer(raw, dtype="<i8").reshape(h["shape"]).astype(np.int64)
    return np.asarray(h, dtype=np.int64)  # plain list (first-cut format)


@dataclass
class Moments:
    """Per-dimension running moments plus one histogram per dimension for quantiles."""

    count: int
    mean_: np.ndarray  # (dims,)
    m2: np.ndarray  # (dims,) sum of squared deviations from the mean
    minimum: np.ndarray
    maximum: np.ndarray
    hist: np.ndarray  # (dims, bins) int64
    lo: float
    hi: float

    @classmethod
    def empty(cls, dims: int, lo: float, hi: float, bins: int = _HIST_BINS) -> Moments:
        return cls(0, np.zeros(dims), np.zeros(dims), np.full(dims, np.inf),
                   np.full(dims, -np.inf), np.zeros((dims, bins), dtype=np.int64), lo, hi)

    @property
    def dims(self) -> int:
        return int(self.mean_.shape[0])

    def add(self, x: np.ndarray) -> None:
        """Fold the rows of x (n, dims) in; non-finite rows are left out (a rule violation,
        reported by the checks; statistics describe the rest).

        One contiguous row per dimension (numpy reduces along a contiguous row 20-30x faster
        than down a column of an (n, 3) array); mean and m2 in one pass around a shift near
        the mean (the running mean, else the first values): m2 = sum((x - k)^2) - n (mean -
        k)^2 is then free of cancellation; one scratch buffer, reused in place for the bins.
        """
        dims = self.dims
        xt = np.ascontiguousarray(np.asarray(x).reshape(-1, dims).T, dtype=np.float64)
        finite = np.isfinite(xt).all(axis=0)
        if not finite.all():
            xt = xt[:, finite]
        n_b = xt.shape[1]
        if n_b == 0:
            return
        k = (self.mean_ if self.count else xt[:, 0]).copy()
        t = np.subtract(xt, k[:, None])
        s1 = t.sum(axis=1)
        m2_b = np.maximum(np.einsum("ij,ij->i", t, t) - s1 * s1 / n_b, 0.0)
        self._merge(n_b, k + s1 / n_b, m2_b)
        self.minimum = np.minimum(self.minimum, xt.min(axis=1))
        self.maximum = np.maximum(self.maximum, xt.max(axis=1))
        bins = self.hist.shape[1]
        np.subtract(xt, self.lo, out=t)  # each value's bin: (x - lo) / (hi - lo) * bins
        t /= self.hi - self.lo
        t *= bins
        np.clip(t, 0, bins - 1, out=t)
        pos = t.astype(np.int64)
        pos += (np.arange(dims, dtype=np.int64) * bins)[:, None]
        self.hist += np.bincount(pos.ravel(), minlength=dims * bins).reshape(dims, bins)

    def _merge(self, n_b: int, mean_b: np.ndarray, m2_b: np.ndarray) -> None:
        n_a = self.count
        n = n_a + n_b
        delta = mean_b - self.mean_
        self.mean_ = self.mean_ + delta * (n_b / n)
        self.m2 = self.m2 + m2_b + np.square(delta) * (n_a * n_b / n)
        self.count = n

    def merge(self, other: Moments) -> None:
        """Fold another accumulator of the same field into this one (order does not matter)."""
        if other.count == 0:
            return
        self._merge(other.count, other.mean_, other.m2)
        self.minimum = np.minimum(self.minimum, other.minimum)
        self.maximum = np.maximum(self.maximum, other.maximum)
        self.hist = self.hist + other.hist

    @property
    def mean(self) -> np.ndarray:
        return self.mean_.copy()

    @property
    def std(self) -> np.ndarray:
        """Population std; 0 (never NaN) for a constant or empty dimension."""
        return np.sqrt(np.maximum(self.m2 / max(self.count, 1), 0.0))

    def guarded_std(self) -> np.ndarray:
        """std where it is >= STD_FLOOR, else 1: dividing by it never explodes or gives NaN."""
        s = self.std
        return np.where(s >= STD_FLOOR, s, 1.0)

    def quantiles(self, qs: tuple[float, ...] = QUANTILES) -> dict[str, list[float]]:
        """Per-dimension quantiles from the histogram, interpolated within the bin."""
        if self.count == 0:
            return {}
        bins = self.hist.shape[1]
        width = (self.hi - self.lo) / bins
        out: dict[str, list[float]] = {}
        for q in qs:
            vals = []
            for d in range(self.dims):
                h = self.hist[d]
                cdf = np.cumsum(h)
                target = q * cdf[-1]
                b = int(np.searchsorted(cdf, target, side="left"))
                b = min(b, bins - 1)
                below = cdf[b - 1] if b > 0 else 0
                frac = (target - below) / h[b] if h[b] else 0.5
                v = self.lo + (b + frac) * width
                vals.append(float(np.clip(v, self.minimum[d], self.maximum[d])))
            out[_qname(q)] = vals
        return out

    def to_dict(self) -> dict[str, Any]:
        std = self.std
        return {
            "count": self.count,
            "mean": self.mean_.tolist(),
            "std": self.guarded_std().tolist(),
            "std_raw": std.tolist(),
            "zero_variance": (std < STD_FLOOR).tolist() if self.count else [],
            "min": self.minimum.tolist() if self.count else [],
            "max": self.maximum.tolist() if self.count else [],
            "quantiles": self.quantiles(),
            "_m2": self.m2.tolist(),
            "_sum": (self.mean_ * self.count).tolist(),
            "_hist": _encode_hist(self.hist),
            "_range": [self.lo, self.hi],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Moments:
        dims = len(d["mean"]) if d.get("mean") else len(d["_sum"])
        hist = _decode_hist(d["_hist"])
        if hist.ndim == 1:  # first-cut format: one pooled histogram; spread it to every dim
            hist = np.tile(hist, (dims, 1))
        lo, hi = d["_range"]
        m = cls.empty(dims, lo, hi, bins=hist.shape[1])
        m.count = int(d["count"])
        if m.count:
            if "_m2" in d:
                m.mean_ = np.asarray(d["mean"], dtype=np.float64)
                m.m2 = np.asarray(d["_m2"], dtype=np.float64)
            else:  # first-cut format kept sums of squares
                total = np.asarray(d["_sum"], dtype=np.float64)
                m.mean_ = total / m.count
                m.m2 = np.maximum(np.asarray(d["_sumsq"]) - total * m.mean_, 0.0)
            m.minimum = np.asarray(d["min"], dtype=np.float64)
            m.maximum = np.asarray(d["max"], dtype=np.float64)
        m.hist = hist
        return m


class StatsAccumulator:
    """Everything `info`, normalisers and dataset cards need, merged episode by episode."""

    def __init__(self) -> None:
        self.episodes = 0
        self.transitions = 0
        self.split = {"left": 0, "right": 0, "both": 0}
        self.grasp_index_hist = np.zeros(70, dtype=np.int64)
        self.fields = {k: Moments.empty(_DIMS[k], *_RANGES[k]) for k in _DIMS}

    def add_arrays(
        self, states: np.ndarray, active: np.ndarray, index: np.ndarray, delta: np.ndarray
    ) -> None:
        """One episode given as arrays: states (T+1, N, 3), active/index (T, 2), delta (T, 2, 2)."""
        self.episodes += 1
        self.transitions += int(active.shape[0])
        self.add_actions(np.asarray(active, dtype=bool), index, delta)
        self.fields["state"].add(states.reshape(-1, 3))
        self.fields["displacement"].add(np.diff(states, axis=0).reshape(-1, 3))

    def add_actions(self, a: np.ndarray, index: np.ndarray, delta: np.ndarray) -> None:
        """The action statistics of transitions: active a (T, 2) bool, index (T, 2), delta
        (T, 2, 2) (hand split, grasp-index histogram, deltas and their magnitudes)."""
        self.split["left"] += int((a[:, 0] & ~a[:, 1]).sum())
        self.split["right"] += int((~a[:, 0] & a[:, 1]).sum())
        self.split["both"] += int((a[:, 0] & a[:, 1]).sum())
        idx = np.asarray(index)[a].astype(np.int64)
        n = self.grasp_index_hist.shape[0]
        self.grasp_index_hist += np.bincount(idx[(idx >= 0) & (idx < n)], minlength=n)
        deltas = np.asarray(delta)[a]
        self.fields["delta"].add(deltas)
        self.fields["delta_magnitude"].add(np.linalg.norm(deltas, axis=-1)[:, None])

    def add_record(self, rec: EpisodeRecord) -> None:
        self.add_arrays(rec.states, rec.active, rec.index, rec.delta)

    def add_records(self, records: Sequence[EpisodeRecord], batch: int = 64) -> None:
        """Many episodes, `batch` at a time: the same counts, histograms and extremes as
        `add_record` one by one, moments equal to float round-off (merged per batch, not per
        episode). Why: per-episode numpy calls were ~2 ms an episode, more than the Parquet
        write of its rows."""
        for i in range(0, len(records), batch):
            group = records[i:i + batch]
            states = [np.asarray(r.states) for r in group]
            active = np.concatenate([np.asarray(r.active, dtype=bool) for r in group])
            index = np.concatenate([np.asarray(r.index) for r in group])
            delta = np.concatenate([np.asarray(r.delta) for r in group])
            self.episodes += len(group)
            self.transitions += int(active.shape[0])
            self.add_actions(active, index, delta)
            self.fields["state"].add(np.concatenate(states).reshape(-1, 3))
            self.fields["displacement"].add(
                np.concatenate([np.diff(s, axis=0) for s in states]).reshape(-1, 3))

    def merge(self, other: StatsAccumulator) -> None:
        """Fold another dataset's statistics into this one (e.g. several folders)."""
        self.episodes += other.episodes
        self.transitions += other.transitions
        for k, v in other.split.items():
            self.split[k] = self.split.get(k, 0) + v
        self.grasp_index_hist = self.grasp_index_hist + other.grasp_index_hist
        for k, m in other.fields.items():
            if k in self.fields:
                self.fields[k].merge(m)
            else:
                self.fields[k] = m

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "transitions": self.transitions,
            "action_split": dict(self.split),
            "grasp_index_hist": self.grasp_index_hist.tolist(),
            "fields": {k: v.to_dict() for k, v in self.fields.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> StatsAccumulator:
        acc = cls()
        if not d or "fields" not in d:
            return acc
        acc.episodes = int(d["episodes"])
        acc.transitions = int(d["transitions"])
        acc.split = dict(d["action_split"])
        acc.grasp_index_hist = np.asarray(d["grasp_index_hist"], dtype=np.int64)
        acc.fields = {k: Moments.from_dict(v) for k, v in d["fields"].items()}
        return acc

    @classmethod
    def parse(cls, d: Any, *, file: str | None = None) -> StatsAccumulator:
        """`from_dict` of a block read from disk, every way it can be malformed one
        `DatasetCorruptError` line (a damaged `stats` crashed `info` and resumed writers):
        the fields and their dimensions, non-negative counts, histograms of the right shape."""
        from dlo_data.errors import DatasetCorruptError

        if not isinstance(d, Mapping):
            raise DatasetCorruptError(f"malformed stats block: expected an object, got "
                                      f"{type(d).__name__}", file=file)
        if not d:
            return cls()
        if "fields" not in d:
            raise DatasetCorruptError("malformed stats block: no 'fields'", file=file)
        try:
            acc = cls.from_dict(d)
        except (KeyError, TypeError, ValueError, IndexError, AttributeError, zlib.error) as exc:
            raise DatasetCorruptError(f"malformed stats block ({type(exc).__name__}: {exc})",
                                      file=file) from None
        problem = acc._shape_problem()
        if problem:
            raise DatasetCorruptError(f"malformed stats block: {problem}", file=file)
        return acc

    def _shape_problem(self) -> str:
        if self.episodes < 0 or self.transitions < 0:
            return "negative episode or transition count"
        if set(self.split) != {"left", "right", "both"}:
            return f"action_split has keys {sorted(self.split)}, not left, right, both"
        if self.grasp_index_hist.ndim != 1:
            return "grasp_index_hist is not a list of counts"
        if set(self.fields) != set(_DIMS):
            return f"fields are {sorted(self.fields)}, not {sorted(_DIMS)}"
        for k, m in self.fields.items():
            dims = _DIMS[k]
            if m.count < 0:
                return f"fields.{k}.count is negative"
            if m.hist.ndim != 2 or m.hist.shape[0] != dims:
                return f"fields.{k} histogram has shape {list(m.hist.shape)}, not ({dims}, bins)"
            arrays = [m.mean_, m.m2] + ([m.minimum, m.maximum] if m.count else [])
            if any(np.shape(a) != (dims,) for a in arrays):
                return f"fields.{k} moments are not {dims} values each"
        return ""
