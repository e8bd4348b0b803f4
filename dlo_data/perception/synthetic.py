"""Random rope states with known truth, for the renderer's tests and the accuracy benchmark.

A state is N points 0.01 m apart: a smooth random planar curve lying on the table (centres at
z = radius), optionally with a forced loop (a self-crossing), a lifted stretch (as if a gripper held
it) and, at every self-crossing, the upper strand raised by one diameter so the ropes touch
instead of interpenetrating.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SyntheticRope:
    state: np.ndarray  # (N, 3) float32, table frame, m
    crossings: int  # self-crossings seen from above
    lifted_index: int | None  # segment a gripper holds up, if any
    lift_height: float = 0.0
    info: dict = field(default_factory=dict)


def _renormalise(p: np.ndarray, seg: float) -> np.ndarray:
    """Keep directions, restore each segment to `seg` (growing outwards from the middle)."""
    out = p.copy()
    mid = len(p) // 2
    for k in range(mid, len(p) - 1):
        d = p[k + 1] - p[k]
        out[k + 1] = out[k] + seg * d / np.linalg.norm(d)
    for k in range(mid, 0, -1):
        d = p[k - 1] - p[k]
        out[k - 1] = out[k] + seg * d / np.linalg.norm(d)
    return out


def _segment_crossings(xy: np.ndarray) -> list[tuple[int, int, float, float]]:
    """(i, j, ti, tj) for every pair of non-adjacent 2D segments that intersect."""
    a, b = xy[:-1], xy[1:]
    n = len(a)
    i, j = np.triu_indices(n, k=2)
    p, r = a[i], b[i] - a[i]
    q, s = a[j], b[j] - a[j]
    den = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[:, 0] * s[:, 1] - qp[:, 1] * s[:, 0]) / den
        u = (qp[:, 0] * r[:, 1] - qp[:, 1] * r[:, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    return [(int(i[k]), int(j[k]), float(t[k]), float(u[k])) for k in np.flatnonzero(ok)]


def _bump(s: np.ndarray, centre: float, half_width: float) -> np.ndarray:
    x = np.clip(np.abs(s - centre) / half_width, 0, 1)
    return 0.5 * (1 + np.cos(np.pi * x))


def random_rope(
    rng: np.random.Generator,
    *,
    n: int = 70,
    seg: float = 0.01,
    radius: float = 0.005,
    loop: bool | None = None,
    lift: bool | None = None,
    half_extent: tuple[float, float] = (0.30, 0.22),
    max_tries: int = 200,
    crossings: int | None = None,
) -> SyntheticRope:
    """One random state; `loop`/`lift` None = random (40 % / 30 %), True/False = forced.

    `crossings` (issue 37's harder set) asks for exactly that many self-crossings: as many
    loops, each turning 1.03-1.4 full turns (crossing angles from ~10 deg to steep) anywhere
    from near an end to the middle; `info` then gives each crossing's angle and its arc
    distance from the nearer rope end. None keeps the default draw (and its random stream)."""
    if crossings is not None:
        loop = crossings > 0
    want_loop = bool(rng.random() < 0.4) if loop is None else loop
    want_lift = bool(rng.random() < 0.3) if lift is None else lift
    s = np.arange(n) * seg
    length = s[-1]
    for _ in range(max_tries):
        kappa = np.zeros(n)
        for j in range(1, 5):
            amp = rng.normal(0, 5.0 / j)
            kappa += amp * np.sin(2 * np.pi * j * s / length + rng.uniform(0, 6.3))
        if crossings is not None:
            for _ in range(crossings):
                w = rng.uniform(0.03, 0.08)
                s0 = rng.uniform(0.06, 0.94) * length
                turn = rng.uniform(1.03, 1.4)
                kappa += rng.choice([-1, 1]) * 2 * np.pi * turn / (w * np.sqrt(2 * np.pi)) \
                    * np.exp(-((s - s0) ** 2) / (2 * w * w))
        elif want_loop:
            w = rng.uniform(0.05, 0.09)
            s0 = rng.uniform(0.2, 0.5) * length + 0.15 * length
            kappa += rng.choice([-1, 1]) * 2 * np.pi * 1.1 / (w * np.sqrt(2 * np.pi)) * np.exp(
                -((s - s0) ** 2) / (2 * w * w)
            )
        theta = rng.uniform(0, 2 * np.pi) + np.concatenate([[0], np.cumsum(kappa[:-1] * seg)])
        xy = np.concatenate([[[0.0, 0.0]], np.cumsum(seg * np.column_stack(
            [np.cos(theta[:-1]), np.sin(theta[:-1])]), axis=0)])
        p = np.column_stack([xy, np.full(n, radius)])
        lifted_index, height = None, 0.0
        if want_lift:
            lifted_index = int(rng.integers(8, n - 8))
            height = float(rng.uniform(0.02, 0.08))
            p[:, 2] += height * _bump(s, s[lifted_index], rng.uniform(0.12, 0.2))
            p = _renormalise(p, seg)
        for _pass in range(2):  # renormalising moves crossings a little: fix them twice
            raise_z = np.zeros(n)
            for i, j, ti, tj in _segment_crossings(p[:, :2]):
                zi = p[i, 2] + ti * (p[i + 1, 2] - p[i, 2])
                zj = p[j, 2] + tj * (p[j + 1, 2] - p[j, 2])
                if abs(zi - zj) < 0.1 * radius:
                    upper = rng.random() < 0.5
                else:
                    upper = zi > zj
                top, t_top, need = (i, ti, zj - zi) if upper else (j, tj, zi - zj)
                need = max(0.0, need + 2.04 * radius)
                raise_z = np.maximum(raise_z, need * _bump(s, s[top] + t_top * seg, 0.035))
            p[:, 2] += raise_z
            p = _renormalise(p, seg)
        # lay the long axis along x (the image's long side), then centre the bounding box
        c = p[:, :2] - p[:, :2].mean(axis=0)
        _, vecs = np.linalg.eigh(c.T @ c)
        rot = vecs[:, ::-1] * rng.choice([-1, 1], size=2)
        p[:, :2] = c @ rot
        p[:, :2] -= (p[:, :2].max(axis=0) + p[:, :2].min(axis=0)) / 2
        if np.any(np.abs(p[:, :2]).max(axis=0) > np.asarray(half_extent)):
            continue
        if (p[:, 2] < radius - 1e-6).any():
            continue
        # touching is fine, interpenetration is not: 3D distance of non-neighbours >= diameter
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
        far = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :]) >= 3
        if (d[far] < 1.9 * radius).any():
            continue
        final = _segment_crossings(p[:, :2])
        if want_loop and not final:
            continue
        if crossings is not None and len(final) != crossings:
            continue
        # every crossing must have its strands a diameter apart in z where they cross
        good = True
        for i, j, ti, tj in final:
            zi = p[i, 2] + ti * (p[i + 1, 2] - p[i, 2])
            zj = p[j, 2] + tj * (p[j + 1, 2] - p[j, 2])
            if abs(zi - zj) < 1.9 * radius:
                good = False
        if not good:
            continue
        info = {} if crossings is None else crossing_geometry(p, final)
        return SyntheticRope(p.astype(np.float32), len(final), lifted_index, height, info)
    raise RuntimeError("could not draw a valid random rope state; relax half_extent")


def crossing_geometry(p: np.ndarray, found: list[tuple[int, int, float, float]] | None = None
                      ) -> dict[str, list[float]]:
    """Each self-crossing's angle (deg, 0-90) and arc distance (m) from the nearer rope end of
    either strand: what makes a crossing hard to read (shallow, or next to an end)."""
    p = np.asarray(p, np.float64)
    found = _segment_crossings(p[:, :2]) if found is None else found
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    angles, ends = [], []
    for i, j, ti, tj in found:
        a, b = p[i + 1, :2] - p[i, :2], p[j + 1, :2] - p[j, :2]
        c = abs(float(a @ b)) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12)
        angles.append(float(np.degrees(np.arccos(min(c, 1.0)))))
        si, sj = cum[i] + ti * seg[i], cum[j] + tj * seg[j]
        ends.append(float(min(si, total - si, sj, total - sj)))
    return {"crossing_deg": angles, "crossing_end_m": ends}
