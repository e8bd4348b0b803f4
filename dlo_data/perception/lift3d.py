"""2D centreline -> 3D rope centre in the table frame.

Each centreline pixel is back-projected twice: onto the plane z = radius (the centre of a rope
lying flat: far less noisy than measured depth) and at its measured depth plus one radius along
the ray (the surface seen is the rope's top). Where the measured centre height is near the radius
the plane wins, where it is clearly above it the depth wins, with a blend in between. At a
self-crossing the lower strand sees the upper strand's depth, so its occluded stretch is filled
from its neighbours instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dlo_data.perception.camera import CameraModel
from dlo_data.perception.numeric import median, row_norms
from dlo_data.perception.profile import LiftSpec, RopeSpec


@dataclass
class LiftedChain:
    points: np.ndarray  # (M, 3) float64 table frame, metres
    valid_depth: np.ndarray  # (M,) bool: measured depth was used (not occluded, not missing)
    lift_weight: np.ndarray  # (M,) 0 = on the table plane, 1 = measured depth
    occluded: np.ndarray  # (M,) bool: under another strand at a crossing
    surface_m: np.ndarray | None = None  # (M,) measured surface height above the table; NaN
    # where depth is missing or occluded (a lying rope's top is at 2 r, the table at 0)


def sample_depth(depth: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    """Median of the valid (non-zero) depth counts in a (2 half + 1)^2 window; NaN if none."""
    H, W = depth.shape
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    offs = np.arange(-half, half + 1)
    du, dv = np.meshgrid(offs, offs)
    uu = np.clip(u[:, None] + du.ravel()[None, :], 0, W - 1)
    vv = np.clip(v[:, None] + dv.ravel()[None, :], 0, H - 1)
    win = depth[vv, uu].astype(np.float64)
    win[win == 0] = np.nan
    # np.nanmedian row by row, without its masked-array path (~1 ms a frame): NaNs sort last,
    # so the median of a row's n valid values sits at (n - 1) // 2 and n // 2
    win.sort(axis=1)
    n = np.isfinite(win).sum(axis=1)
    lo = np.take_along_axis(win, np.maximum((n - 1) // 2, 0)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(win, (n // 2)[:, None], axis=1)[:, 0]
    return np.where(n > 0, (lo + hi) / 2, np.nan)


def _fill(x: np.ndarray) -> np.ndarray:
    """Linear interpolation over NaNs along the chain (constant beyond the ends)."""
    ok = np.isfinite(x)
    if ok.all() or not ok.any():
        return x
    i = np.arange(len(x))
    return np.interp(i, i[ok], x[ok])


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter1d, median_filter

    if sigma <= 0 or len(x) < 3:
        return x
    k = max(3, int(2 * sigma) | 1)
    return gaussian_filter1d(median_filter(x, size=k, mode="nearest"), sigma, mode="nearest")


def _runs(tags: np.ndarray, node: int) -> list[tuple[int, int]]:
    idx = np.flatnonzero(tags == node)
    if not len(idx):
        return []
    cuts = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[cuts + 1]])
    ends = np.concatenate([idx[cuts], [idx[-1]]])
    return list(zip(starts.tolist(), ends.tolist()))


def occluded_at_crossings(
    uv: np.ndarray, height: np.ndarray, tags: np.ndarray, width_px: float
) -> np.ndarray:
    """Points of the lower strand hidden under the upper one at each crossing node."""
    occ = np.zeros(len(uv), dtype=bool)
    span = int(max(3 * width_px, 10))
    for node in np.unique(tags[tags >= 0]):
        runs = _runs(tags, int(node))
        if len(runs) != 2:
            continue
        windows = [(max(s - span, 0), min(e + span + 1, len(uv))) for s, e in runs]
        level = []
        for (s, e), (w0, w1) in zip(runs, windows):
            around = np.concatenate([height[w0:s], height[e + 1:w1]])
            around = around[np.isfinite(around)]
            level.append(median(around) if len(around) else np.nan)
        if not np.all(np.isfinite(level)):
            continue
        lower, upper = (0, 1) if level[0] <= level[1] else (1, 0)
        lw, uw = windows[lower], windows[upper]
        lo_pts, up_pts = uv[lw[0]:lw[1]], uv[uw[0]:uw[1]]
        du = lo_pts[:, None, 0] - up_pts[None, :, 0]  # np.linalg.norm(..., axis=2)'s sums
        dv = lo_pts[:, None, 1] - up_pts[None, :, 1]
        d = np.sqrt(du * du + dv * dv).min(axis=1)
        occ[lw[0]:lw[1]] |= d < 0.5 * width_px + 2.0
    return occ


def lift_chain(
    uv: np.ndarray,
    depth: np.ndarray,
    camera: CameraModel,
    rope: RopeSpec,
    spec: LiftSpec,
    node_of_point: np.ndarray | None = None,
    width_px: float = 8.0,
) -> LiftedChain:
    """3D centre (table frame) of every centreline pixel; see the module docstring."""
    r = rope.radius_m
    rays = camera.rays(uv)  # camera z = 1
    C = camera.origin
    unit = rays / row_norms(rays)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_flat = (r - C[2]) / rays[:, 2]
    flat = C + t_flat[:, None] * rays
    counts = sample_depth(depth, uv, spec.depth_window_px)
    z = counts * camera.depth_scale
    centre = C + z[:, None] * rays + r * unit
    height = centre[:, 2]
    tags = node_of_point if node_of_point is not None else np.full(len(uv), -1)
    occ = occluded_at_crossings(uv, height, tags, width_px) | (tags == -2)  # bridged gaps
    z = np.where(occ, np.nan, z)
    valid = np.isfinite(z)
    surface = np.where(valid, height + r, np.nan)
    if not valid.any():
        return LiftedChain(flat, valid, np.zeros(len(uv)), occ, surface)
    z_s = _smooth(_fill(z), spec.smooth_px)
    measured = C + z_s[:, None] * rays + r * unit
    h_s = measured[:, 2]
    span = max(spec.lifted_above_m - spec.flat_below_m, 1e-6)
    w = np.clip((h_s - r - spec.flat_below_m) / span, 0.0, 1.0)
    # occluded stretches take the lift of their neighbours (w is already filled through them)
    pts = (1 - w)[:, None] * flat + w[:, None] * measured
    return LiftedChain(pts, valid, w, occ, surface)
