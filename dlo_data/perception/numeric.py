"""Small numeric helpers of the per-frame loops: NumPy's own arithmetic without its wrappers.

A 640x480 frame calls these a few dozen times on arrays of tens to a few thousand values, where
np.linalg.norm's and np.median's argument handling (10-25 us a call) cost more than the
arithmetic. Each helper performs the same floating-point operations in the same order as the
NumPy function it replaces, so results are bit-identical (checked on the robustness set and
the mBEST photos when they were introduced).
"""

from __future__ import annotations

import numpy as np


def row_norms(x: np.ndarray) -> np.ndarray:
    """np.linalg.norm(x, axis=1): the square roots of add.reduce of the squares.

    add.reduce over a row of 2 or 3 adds its squares left to right, (s0 + s1) + s2; those
    additions column by column are the same floats without a reduction's per-row loop."""
    x = np.asarray(x)
    if x.dtype.kind != "f":
        x = x.astype(float)
    sq = x * x
    if sq.ndim == 2 and sq.shape[1] == 2:
        return np.sqrt(sq[:, 0] + sq[:, 1])
    if sq.ndim == 2 and sq.shape[1] == 3:
        return np.sqrt(sq[:, 0] + sq[:, 1] + sq[:, 2])
    return np.sqrt(np.add.reduce(sq, axis=1))


def segment_lengths(points: np.ndarray) -> np.ndarray:
    """Lengths of a polyline's segments: np.linalg.norm(np.diff(points, axis=0), axis=1)."""
    p = np.asarray(points)
    return row_norms(p[1:] - p[:-1])


def median(a: np.ndarray):
    """np.median of a float array (flattened): the same partition, the same mean of the middle
    two values ((a + b) / 2, exact halving), NaN when the data holds a NaN. Other dtypes and
    empty arrays go to np.median itself."""
    a = np.asarray(a)
    n = a.size
    if a.dtype.kind != "f" or n == 0:
        return np.median(a)
    a = a.ravel()
    k = n // 2
    if n % 2:
        part = np.partition(a, (k, n - 1))
        mid = part[k]
    else:
        part = np.partition(a, (k - 1, k, n - 1))
        mid = (part[k - 1] + part[k]) / 2
    return part[n - 1] if np.isnan(part[n - 1]) else mid
