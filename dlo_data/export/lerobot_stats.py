"""LeRobot's per-episode and dataset statistics, computed a block of episodes at a time.

LeRobot stores, per episode and per feature, the per-dimension min, max, mean, std, count and
the quantiles of `dlo_data.lerobot_format.QUANTILES` (`meta/episodes/*.parquet`), and their
aggregate over the dataset (`meta/stats.json`, as its `aggregate_stats` combines them: exact
moments, count-weighted quantiles).

Why vectorised: one `np.quantile` per episode and feature cost 29 of 37 s of an export of 500
episodes (25,000 calls; docs/full-scale.md). Here the episodes of a block that share a length
are one (episodes, length, dims) array: one sort along the length axis gives every quantile,
with numpy's own "linear" interpolation replayed on the sorted values, so the per-episode
figures are bit for bit what `np.quantile` and `ndarray.min/max/mean/std` give one episode at
a time (tests/test_export_lerobot.py checks this for lengths 1 to 80).

Why streaming: the aggregate keeps running sums only; the variance needs the dataset mean
first, so it is a second pass over the per-episode means and stds read back from the episode
files already written (`DatasetStats.add_variance`). Memory is one block, not the dataset.
"""

from __future__ import annotations

import numpy as np

from dlo_data.lerobot_format import QUANTILES

STAT_NAMES = ("min", "max", "mean", "std", "count",
              *(f"q{round(q * 100):02d}" for q in QUANTILES))


def episode_stats(values: np.ndarray, lengths: np.ndarray) -> dict[str, np.ndarray]:
    """Per-episode stats of one feature: `values` (rows, ...) holds consecutive episodes of
    `lengths` rows each. Returns name -> (episodes, dims) float64 ("count": int64, dims 1)."""
    raw = np.asarray(values)
    raw = raw.reshape(len(raw), -1)
    x = raw.astype(np.float64)
    lengths = np.asarray(lengths, dtype=np.int64)
    n_ep, dims = len(lengths), x.shape[1]
    if int(lengths.sum()) != len(x) or (lengths < 1).any():
        raise ValueError("lengths must be positive and add up to the rows of values")
    out = {k: np.empty((n_ep, dims)) for k in STAT_NAMES if k != "count"}
    out["count"] = lengths[:, None].copy()
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    for n in np.unique(lengths):
        sel = np.flatnonzero(lengths == n)
        if len(sel) == n_ep:  # all episodes of the block this long: a view, no gather
            x3, raw3 = x.reshape(n_ep, int(n), dims), raw.reshape(n_ep, int(n), dims)
        else:
            rows = starts[sel, None] + np.arange(n)
            x3, raw3 = x[rows], raw[rows]
        out["min"][sel] = x3.min(1)
        out["max"][sel] = x3.max(1)
        out["mean"][sel] = x3.mean(1)
        out["std"][sel] = x3.std(1)
        # sorted in the feature's own dtype (float32 states: less to move), then widened:
        # the cast to float64 is exact and keeps the order, so the quantiles are the same
        ordered = np.sort(raw3, axis=1).astype(np.float64)
        has_nan = np.isnan(ordered[:, -1])  # NaN sorts last; np.quantile gives NaN there
        for q in QUANTILES:
            qv = _quantile_sorted(ordered, int(n), q)
            if has_nan.any():
                qv[has_nan] = np.nan
            out[f"q{round(q * 100):02d}"][sel] = qv
    return out


def _quantile_sorted(ordered: np.ndarray, n: int, q: float) -> np.ndarray:
    """Quantile q along axis 1 of values sorted along it, as `np.quantile(method="linear")`
    computes it (numpy 2.x `_quantile`: virtual index (n - 1) q, then `_lerp`)."""
    virtual = (n - 1) * q
    below = int(np.floor(virtual))
    if virtual >= n - 1:
        below = above = n - 1
    else:
        above = below + 1
    gamma = virtual - below
    a, b = ordered[:, below], ordered[:, above]
    diff = b - a
    if gamma >= 0.5:
        return b - diff * (1 - gamma)
    return a + diff * gamma


class DatasetStats:
    """`meta/stats.json` of one feature from per-episode stats fed a block at a time.

    min/max/count and the count-weighted sums of means and quantiles are running; `mean()` is
    final once every block was added. The variance then takes one more pass: feed each
    block's per-episode means, stds and counts to `add_variance` (LeRobot's formula: the
    count-weighted mean of std^2 + (mean_e - mean)^2).
    """

    def __init__(self) -> None:
        self.total = 0
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None
        self.sums: dict[str, np.ndarray] = {}
        self.var_sum: np.ndarray | None = None

    def add(self, s: dict[str, np.ndarray]) -> None:
        c = s["count"][:, 0].astype(np.float64)[:, None]
        self.total += int(s["count"].sum())
        self.min = s["min"].min(0) if self.min is None else np.minimum(self.min, s["min"].min(0))
        self.max = s["max"].max(0) if self.max is None else np.maximum(self.max, s["max"].max(0))
        for k in STAT_NAMES:
            if k not in ("min", "max", "std", "count"):
                part = (s[k] * c).sum(0)
                self.sums[k] = part if k not in self.sums else self.sums[k] + part

    def mean(self) -> np.ndarray:
        return self.sums["mean"] / self.total

    def add_variance(self, mean: np.ndarray, std: np.ndarray, count: np.ndarray) -> None:
        c = count.reshape(-1).astype(np.float64)[:, None]
        part = ((std**2 + (mean - self.mean()) ** 2) * c).sum(0)
        self.var_sum = part if self.var_sum is None else self.var_sum + part

    def result(self) -> dict[str, list]:
        if self.min is None or self.max is None or self.var_sum is None:
            raise ValueError("no episodes (or no variance pass) added")
        out = {"min": self.min, "max": self.max, "mean": self.mean(),
               "std": np.sqrt(self.var_sum / self.total), "count": np.array([self.total])}
        for k in STAT_NAMES[5:]:
            out[k] = self.sums[k] / self.total
        return {k: v.tolist() for k, v in out.items()}
