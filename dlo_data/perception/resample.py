"""Equal-arc-length resampling and consistent end order.

The state convention (docs/findings.md, 'The rope state'; render.py): N points, the first and
last at the rope's end-cap centres, neighbours equally spaced along the rope.
"""

from __future__ import annotations

import numpy as np

from dlo_data.perception.numeric import row_norms, segment_lengths


def arc_length(points: np.ndarray) -> float:
    return float(segment_lengths(points).sum()) if len(points) > 1 else 0.0


def resample(points: np.ndarray, n: int = 70) -> np.ndarray:
    """n points at equal arc length along a polyline (M, D), both ends included."""
    p = np.asarray(points, dtype=np.float64)
    seg = segment_lengths(p)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if len(p) < 2 or cum[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    s = np.linspace(0.0, cum[-1], n)
    return np.column_stack([np.interp(s, cum, p[:, k]) for k in range(p.shape[1])])


def orient(points: np.ndarray, previous: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """Order the points like `previous` (flip if closer reversed); without it, start at the end
    with the smaller x (then y) so a sequence of frames starts from a stable end."""
    p = np.asarray(points)
    if previous is not None and np.shape(previous) == p.shape:
        prev = np.asarray(previous, dtype=np.float64)
        direct = row_norms(p - prev).sum()
        flipped = row_norms(p[::-1] - prev).sum()
        return (p[::-1].copy(), True) if flipped < direct else (p, False)
    if (p[-1, 0], p[-1, 1]) < (p[0, 0], p[0, 1]):
        return p[::-1].copy(), True
    return p, False


def point_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-point distances under the better of the two orders (scoring is order-invariant)."""
    e = np.linalg.norm(estimate - truth, axis=1)
    f = np.linalg.norm(estimate[::-1] - truth, axis=1)
    return e if e.mean() <= f.mean() else f
