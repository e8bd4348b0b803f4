"""Depth check of a traced chain's crossings: does the depth image agree with how it crossed?

A rope lying on a table shows its top one diameter (2 r) above the table; higher only where it
lies on another strand (a self-crossing: the upper strand's top 4 r up) or where a gripper lifts
it (a long stretch). So measured depth says where the crossings are and which strand is on top,
independently of the skeleton the tracer paired (issue 37: wrong pairings, and crossings merged
into one junction, stored as `ok`). Three disagreements make a frame doubtful:

- **a crossing of the trace with no strand on top**: where the chain crosses itself in the image
  the measured top must be about a diameter above a lying strand's (else the chain crosses over
  a blob or a side-by-side stretch that is no crossing);
- **a strand that changes level through its crossing**: of the two strands through a crossing,
  the upper one is raised on both sides and the lower one on neither; a pairing that joins the
  upper strand's one side to the lower strand's other side is read the wrong way round;
- **a raised patch with no crossing**: a patch of the mask whose measured top stands a
  diameter above a lying rope's, with no crossing of the trace next to it, is a strand lying on
  another one that the trace walked as if it were flat (a rope end on a strand read as a T, two
  crossings merged into one junction); `raised_blobs` + `unexplained_blobs`.

Two more make a frame doubtful (session 12): **a loop too tight to trace** (fewer than
TIGHT_LOOP rope widths of chain between a crossing's two passes: its hole is about a width
across or closed, and the path through the junction cuts the loop's corner by up to 2 cm), and
**crossings merged into one junction** (`merged_crossings`: the chain crosses itself more often
than it passes junctions and than depth shows raised patches).

The tracer itself reads the same depth before any check: `box_heights` is computed once a frame,
and `trace_centreline(height=surface_radii(...))` pairs a junction's branches by the level of
each branch 0.9-2.5 widths out as well as by bending (centreline._level_cost), so that the
upper strand's two sides are joined to each other.

(A fourth check on raised runs along the chain itself was tried and dropped: on 100 crossing
frames of seeds 0 and 2 it caught no wrong frame the others missed, and D405 depth noise made it
reject correct frames of the first robustness set.)

Heights are measured surface heights along the dense chain (`LiftedChain.surface_m`: NaN where
depth is missing or the point is occluded by the upper strand).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dlo_data.perception.numeric import median, segment_lengths

TOP_MIN = 3.2  # the top at a crossing of the trace: at least this many radii (stacked: 4 r)
STEP = 1.2  # radii of level change through a crossing that a strand cannot make
TIGHT_LOOP = 6.5  # rope widths of chain between a crossing's two passes: a shorter loop's
# hole is about a width across or closed, and the path through its junction cuts the corner by
# up to 2 cm (issue 37: it alone rejects 2 frames of seed 2 stored 22 mm off otherwise, and
# 4 correct frames of the 400 of seeds 0/2/5; docs/perception_crossings.md)
LIFT_RUN = 12.0  # a raised patch wider than this many rope widths is a lifted stretch
LIFTED = 5.5  # radii: a raised patch reaching higher is (part of) a lifted stretch, not a
# strand lying on a strand (its top is 4 r up); a gripper's occluder cuts lifted runs short


@dataclass
class CrossingReport:
    """What the depth says about the trace's crossings (all heights in metres)."""

    n_crossings: int = 0  # self-crossings of the traced chain in the image
    n_raised: int = 0  # raised patches of the mask (a strand on a strand: `raised_blobs`)
    problems: list[str] = field(default_factory=list)
    features: dict = field(default_factory=dict)

    @property
    def doubtful(self) -> bool:
        return bool(self.problems)


def _crossings_2d(p: np.ndarray) -> list[tuple[int, int, float, float]]:
    """(i, j, ti, tj) for intersecting non-adjacent segments of the polyline p (M, 2)."""
    from dlo_data.perception.synthetic import _segment_crossings

    return _segment_crossings(p)


def _level(h: np.ndarray, s: np.ndarray, lo: float, hi: float) -> float:
    """Median of the valid heights h at arc positions s in [lo, hi] (NaN if none)."""
    sel = (s >= lo) & (s <= hi) & np.isfinite(h)
    return median(h[sel]) if sel.sum() >= 2 else float("nan")


def _events(found, ssub: np.ndarray, w: float) -> list[tuple[float, float, float, float]]:
    """Geometric crossings grouped into crossing events (sa0, sa1, sb0, sb1: the arc spans of
    both passes, sa < sb): two strands lying along each other at a shallow crossing cross and
    recross a few times within a few widths, one crossing of the rope."""
    events: list[list[float]] = []
    for i, j, ti, tj in found:
        sa = ssub[i] + ti * (ssub[i + 1] - ssub[i])
        sb = ssub[j] + tj * (ssub[j + 1] - ssub[j])
        sa, sb = min(sa, sb), max(sa, sb)
        if sb - sa < 3 * w:
            continue  # a kink of the path, not two strands
        for ev in events:
            if ev[0] - 3 * w <= sa <= ev[1] + 3 * w and ev[2] - 3 * w <= sb <= ev[3] + 3 * w:
                ev[0], ev[1] = min(ev[0], sa), max(ev[1], sa)
                ev[2], ev[3] = min(ev[2], sb), max(ev[3], sb)
                break
        else:
            events.append([sa, sa, sb, sb])
    return [(ev[0], ev[1], ev[2], ev[3]) for ev in events]


def _smoothed(h: np.ndarray, k: int) -> np.ndarray:
    """Running median of the valid heights over k points (NaN stays NaN): depth noise of a
    D405 at 0.6 m is ~3 mm a pixel, a third of the step looked for."""
    out = h.copy()
    ok = np.flatnonzero(np.isfinite(h))
    if len(ok) < k or k < 3:
        return out
    from scipy.ndimage import median_filter

    out[ok] = median_filter(h[ok], size=k, mode="nearest")
    return out


def _disk_top(heights: tuple[np.ndarray, tuple[int, int, int, int]] | None, uv: np.ndarray,
               radius_px: float) -> float:
    """90th percentile of the measured heights (m, `box_heights`) within `radius_px` of the
    image point uv: the top of whatever lies there, however the chain passes through it."""
    if heights is None:
        return float("nan")
    hgt, (x, y, bw, bh) = heights
    cu, cv = float(uv[0]) - x, float(uv[1]) - y
    rr = int(math.ceil(radius_px))
    u0, u1 = max(int(cu) - rr, 0), min(int(cu) + rr + 2, bw)
    v0, v1 = max(int(cv) - rr, 0), min(int(cv) + rr + 2, bh)
    if u0 >= u1 or v0 >= v1:
        return float("nan")
    vv, uu = np.mgrid[v0:v1, u0:u1]
    win = hgt[v0:v1, u0:u1][((uu - cu) ** 2 + (vv - cv) ** 2 <= radius_px ** 2)]
    win = win[win > 0]
    return float(np.percentile(win, 90)) if len(win) >= 3 else float("nan")


def check_crossings(uv: np.ndarray, surface_m: np.ndarray | None, width_px: float,
                    radius_m: float, tags: np.ndarray | None = None,
                    heights: tuple[np.ndarray, tuple[int, int, int, int]] | None = None
                    ) -> CrossingReport:
    """The first two checks of the module docstring on the dense chain uv (M, 2, ~1 px apart)
    and its measured surface heights (M,); `tags` (the tracer's node_of_point) add the junctions
    the chain passes twice as crossings where the smoothed path only touches itself.
    `heights` (`box_heights`): a crossing's top is also read off the height map around the
    crossing point (the chain's own heights miss the upper strand's crown where the path runs
    off its centre line)."""
    rep = CrossingReport()
    if surface_m is None or len(uv) < 8:
        return rep
    w = max(float(width_px), 2.0)
    seg = segment_lengths(uv)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    # the chain every ~half width: a few hundred segments, their pairs in one vector pass
    step = max(0.5 * w, 2.0)
    idx = np.unique(np.searchsorted(s, np.arange(0.0, s[-1], step)).clip(0, len(uv) - 1))
    idx = np.append(idx, len(uv) - 1) if idx[-1] != len(uv) - 1 else idx
    sub, ssub = uv[idx], s[idx]
    r = float(radius_m)
    h = _smoothed(np.asarray(surface_m, np.float64), max(int(round(w)) | 1, 3))
    events = _events(_crossings_2d(sub), ssub, w)
    if tags is not None and len(tags) == len(uv):
        for node in np.unique(tags[tags >= 0]):
            at = np.flatnonzero(tags == node)
            cut = np.flatnonzero(np.diff(at) > 1)
            if len(cut) != 1:
                continue
            a, b = at[: cut[0] + 1], at[cut[0] + 1:]
            ev = (s[a[0]], s[a[-1]], s[b[0]], s[b[-1]])
            if not any(e[0] - 3 * w <= ev[0] <= e[1] + 3 * w and
                       e[2] - 3 * w <= ev[2] <= e[3] + 3 * w for e in events):
                events.append(ev)
    spans: list[tuple[float, float]] = []
    for a0s, a1s, b0s, b1s in events:
        spans += [(a0s, a1s), (b0s, b1s)]
        if b0s - a1s < TIGHT_LOOP * w:
            rep.problems.append(f"a loop of {(b0s - a1s) / w:.1f} rope widths closes at a "
                                "crossing (too tight to trace through its junction)")
        near, far = 0.9 * w, 2.5 * w
        a0, a1 = _level(h, s, a0s - far, a0s - near), _level(h, s, a1s + near, a1s + far)
        b0, b1 = _level(h, s, b0s - far, b0s - near), _level(h, s, b1s + near, b1s + far)
        tops = [_level(h, s, lo - 0.5 * w, hi + 0.5 * w) for lo, hi in ((a0s, a1s), (b0s, b1s))]
        k = int(np.searchsorted(s, 0.5 * (a0s + a1s)).clip(0, len(uv) - 1))
        tops.append(_disk_top(heights, uv[k], 0.75 * w))
        tops = [t for t in tops if np.isfinite(t)]
        top = max(tops) if tops else float("nan")
        levels = np.array([a0, a1, b0, b1])
        rep.features.setdefault("crossings", []).append(
            dict(top=float(top), levels=[float(x) for x in levels], s=(a0s, a1s, b0s, b1s)))
        if np.isfinite(top) and top < TOP_MIN * r:
            rep.problems.append(f"the trace crosses itself where depth shows no strand on top "
                                f"(top {1000 * top:.0f} mm above the table)")
            continue
        if np.all(np.isfinite(levels)):
            traced = abs(a0 - a1) + abs(b0 - b1)
            other = min(abs(a0 - b1) + abs(b0 - a1), abs(a0 - b0) + abs(a1 - b1))
            if traced > STEP * r and traced > other + 0.5 * STEP * r:
                rep.problems.append(
                    f"a strand changes level by {1000 * traced / 2:.0f} mm through a crossing "
                    "(the pairing joins the upper strand to the lower one)")
    rep.n_crossings = len(events)
    return rep


def box_heights(depth: np.ndarray, camera, mask: np.ndarray,
                box: tuple[int, int, int, int] | None = None
                ) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Measured surface height above the table (m) of the mask's pixels in its bounding box
    (x, y, w, h), 5 x 5 median-filtered, 0 off the mask and where depth is missing: single-pixel
    noise of a D405 at 0.6 m is ~3 mm. Computed once a frame: the tracer pairs crossings by it
    (`surface_radii`) and `raised_blobs` finds strands lying on strands in it."""
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    x, y, bw, bh = box if box is not None else cv2.boundingRect(mask.view(np.uint8))
    hgt = np.zeros((bh, bw), np.float32)
    if bw == 0 or bh == 0:
        return hgt, (x, y, bw, bh)
    m = mask[y:y + bh, x:x + bw]
    d = depth[y:y + bh, x:x + bw]
    vv, uu = np.nonzero(m & (d > 0))
    if not len(vv):
        return hgt, (x, y, bw, bh)
    uv = np.column_stack([uu + x, vv + y]).astype(np.float64)
    rays = camera.rays(uv)
    z = d[vv, uu].astype(np.float64) * camera.depth_scale
    hgt[vv, uu] = camera.origin[2] + z * rays[:, 2]
    return cv2.medianBlur(hgt, 5), (x, y, bw, bh)


def surface_radii(heights: tuple[np.ndarray, tuple[int, int, int, int]], mask: np.ndarray,
                  radius_m: float) -> np.ndarray:
    """`box_heights` as a frame-sized image in rope radii, NaN off the mask and where depth is
    missing: what `trace_centreline(height=)` reads a crossing's levels from."""
    hgt, (x, y, bw, bh) = heights
    out = np.full(mask.shape, np.nan, np.float32)
    if bw and bh:
        sub = hgt / np.float32(radius_m)
        sub[(hgt <= 0) | ~mask[y:y + bh, x:x + bw]] = np.nan
        out[y:y + bh, x:x + bw] = sub
    return out


def raised_blobs(depth: np.ndarray, camera, mask: np.ndarray, radius_m: float, width_px: float,
                 box: tuple[int, int, int, int] | None = None,
                 heights: tuple[np.ndarray, tuple[int, int, int, int]] | None = None
                 ) -> list[np.ndarray]:
    """Centres (u, v) of the mask's short raised patches: pixels whose measured surface is more
    than TOP_MIN r above the table (a strand lying on another one), in patches of at least a
    rope width square and at most LIFT_RUN widths across (longer: a lifted stretch).

    `heights`: `box_heights` of the frame where the caller has it."""
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    hgt, (x, y, bw, bh) = heights if heights is not None else \
        box_heights(depth, camera, mask, box)
    if bw == 0 or bh == 0:
        return []
    m = mask[y:y + bh, x:x + bw]
    up = ((hgt > TOP_MIN * radius_m) & m).astype(np.uint8)
    n, lab, stats, cents = cv2.connectedComponentsWithStats(up, connectivity=8)
    w = max(float(width_px), 2.0)
    out = []
    high = None
    for k in range(1, n):
        area = stats[k, cv2.CC_STAT_AREA]
        span = max(stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT])
        if area < 0.8 * w * w or span > LIFT_RUN * w:
            continue
        if high is None:  # per patch: its highest pixel (one labelled pass)
            from scipy import ndimage as ndi

            high = ndi.maximum(hgt, lab, np.arange(n))
        if high[k] > LIFTED * radius_m:
            continue
        out.append(np.array([cents[k, 0] + x, cents[k, 1] + y]))
    return out


def unexplained_blobs(blobs: list[np.ndarray], uv: np.ndarray, rep: CrossingReport,
                      width_px: float) -> list[str]:
    """Raised patches with no crossing event of the trace within 2.5 rope widths."""
    w = max(float(width_px), 2.0)
    seg = segment_lengths(uv)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    pts = []
    for c in rep.features.get("crossings", []):
        a0, a1, b0, b1 = c["s"]
        for lo, hi in ((a0, a1), (b0, b1)):
            k = np.searchsorted(s, [lo, 0.5 * (lo + hi), hi]).clip(0, len(uv) - 1)
            pts.append(uv[k])
    pts_arr = np.concatenate(pts) if pts else np.zeros((0, 2))
    out = []
    for b in blobs:
        if len(pts_arr) and float(np.min(np.hypot(*(pts_arr - b).T))) < 2.5 * w:
            continue
        out.append(f"a strand lies on another at ({b[0]:.0f}, {b[1]:.0f}) px where the trace "
                   "has no crossing")
    return out


def merged_crossings(n_crossings: int, n_junctions: int, n_raised: int) -> str:
    """Why the trace's crossings outnumber what the skeleton and depth show ("" if they do
    not): a chain that crosses itself more often than it passes junctions and than depth
    shows raised patches went through two crossings (or a crossing and a tight loop) merged
    into one junction, whose centre lies off both strands (issue 37, kind 1: paths 15-25 mm
    off over a few points, stored as `ok` before)."""
    if n_crossings <= max(n_junctions, n_raised):
        return ""
    return (f"the trace crosses itself {n_crossings} times through {n_junctions} junction(s) "
            f"and {n_raised} raised patch(es): two crossings merged into one junction")


def unwalked_mask(uv: np.ndarray, mask: np.ndarray, width_px: float,
                  box: tuple[int, int, int, int] | None = None) -> str:
    """Why part of the mask lies off the chain ("" if none does): a patch of rope pixels
    farther than a rope width from the traced chain, at least 2 widths square (a loop the
    trace skipped at a junction it read wrongly; the ends' caps and ragged edges are smaller)."""
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    if len(uv) < 2:
        return ""
    x, y, bw, bh = box if box is not None else cv2.boundingRect(mask.view(np.uint8))
    if bw == 0 or bh == 0:
        return ""
    w = max(float(width_px), 2.0)
    canvas = np.zeros((bh, bw), np.uint8)
    pts = np.round((uv - [x, y]) * 4).astype(np.int32)  # 2 fractional bits
    cv2.polylines(canvas, [pts.reshape(-1, 1, 2)], False, 1, int(round(2.0 * w + 1)),
                  lineType=cv2.LINE_8, shift=2)
    off = (mask[y:y + bh, x:x + bw] & (canvas == 0)).view(np.uint8)
    n, _, stats, cents = cv2.connectedComponentsWithStats(off, connectivity=8)
    if n <= 1:
        return ""
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[k, cv2.CC_STAT_AREA])
    if area < 2.0 * w * w:
        return ""
    return (f"{area / (w * w):.0f} rope widths squared of the mask at ({cents[k, 0] + x:.0f}, "
            f"{cents[k, 1] + y:.0f}) px lie off the traced chain")


def off_mask_run(uv: np.ndarray, tags: np.ndarray, mask: np.ndarray, width_px: float) -> str:
    """Why the chain leaves the rope ("" if it does not): a run of chain points outside the
    mask longer than half a rope width (not a bridged gap): the trace cut across a loop's hole
    or between two strands at a junction it read wrongly."""
    H, W = mask.shape
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    out = ~mask[v, u] & (tags != -2)
    if not out.any():
        return ""
    seg = segment_lengths(uv)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], out.astype(np.int8), [0]])))
    longest = max((s[b - 1] - s[a] for a, b in zip(edges[::2], edges[1::2])), default=0.0)
    w = max(float(width_px), 2.0)
    if longest <= 0.5 * w:
        return ""
    return f"the chain runs {longest / w:.1f} rope widths outside the rope mask"
