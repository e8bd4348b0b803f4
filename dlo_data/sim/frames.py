"""Segment poses of a planar rope in Newton's rod convention, without building a `newton.Rod`.

`newton.Rod` computes its parallel-transport frames in a Python loop (~20 ms a rope); loading
thousands of episodes on a GPU needs the closed form (~0.3 ms), checked against Newton in tests.
"""

from __future__ import annotations

import numpy as np


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions, broadcast over leading axes."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def rope_poses(nodes: np.ndarray) -> np.ndarray:
    """Segment poses (N, 7) for planar node points (N+1, 3): midpoint + rod frame (x, y, z, w).

    The frames are Newton's parallel transport (`newton.Rod.compute_frames`: local +Z rotated onto
    each tangent, no twist), in closed form for a curve in the XY plane: the first frame turns +Z
    onto the first tangent, each later one adds the heading change as a rotation about Z.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    seg = np.diff(nodes, axis=0)
    heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    th0 = heading[0]
    s = np.sqrt(0.5)
    q0 = np.array([-np.sin(th0) * s, np.cos(th0) * s, 0.0, s])
    half = 0.5 * (heading - th0)
    rz = np.stack([np.zeros_like(half), np.zeros_like(half), np.sin(half), np.cos(half)], axis=1)
    quats = _quat_mul(rz, q0[None, :])
    mids = 0.5 * (nodes[1:] + nodes[:-1])
    return np.concatenate([mids, quats], axis=1).astype(np.float32)
