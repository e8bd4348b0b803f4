"""Rope segmentation behind one interface; the backend is named in the profile.

The default (`classical`) needs no weights: CIE Lab distance from the table's colour thresholded by
Otsu (or a profile's HSV range), minus pixels whose measured depth puts them far from the table
(arms, grippers, the floor), morphological clean-up, then the pieces whose summed length best
matches the rope's known length. SAM backends live in `sam.py`; `segmenters.make_segmenter`
picks the backend, importing SAM only when chosen.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Protocol

import numpy as np

from dlo_data.perception.camera import CameraModel
from dlo_data.perception.numeric import median
from dlo_data.perception.profile import PerceptionProfile


@dataclass
class Segmentation:
    """A rope mask and how sure the backend is of it."""

    mask: np.ndarray  # (H, W) bool
    score: float  # backend confidence in [0, 1]
    backend: str
    n_components: int  # foreground pieces after clean-up, before choosing the rope
    area_px: int
    info: dict[str, Any] = field(default_factory=dict)
    # what the backend already knows of its mask, so later stages need not scan it again:
    # its bounding box (x, y, w, h; w == 0 when empty) and its 8-connected pieces (None: unknown)
    box: tuple[int, int, int, int] | None = None
    pieces: int | None = None


class Segmenter(Protocol):
    """What every backend offers: colour (+ optional depth and camera) -> rope mask."""

    name: str

    def segment(
        self, color: np.ndarray, depth: np.ndarray | None = None,
        camera: CameraModel | None = None,
    ) -> Segmentation: ...


def _cv2():
    from dlo_data.perception._deps import require

    return require("cv2", "opencv-python-headless")


def height_above_table(
    uv: np.ndarray, depth_counts: np.ndarray, camera: CameraModel
) -> np.ndarray:
    """Table-frame z (m) of the surface seen at pixels uv (M, 2) with depth counts (M,)."""
    return _height_at(uv[:, 0], uv[:, 1], depth_counts, camera, uv)


def _height_at(u: np.ndarray, v: np.ndarray, depth_counts: np.ndarray, camera: CameraModel,
               uv: np.ndarray | None = None) -> np.ndarray:
    """`height_above_table` of pixels given as columns u and rows v (no (M, 2) stack)."""
    z = depth_counts.astype(np.float64) * camera.depth_scale
    if any(camera.distortion):
        uv = np.column_stack([u, v]) if uv is None else uv
        return camera.origin[2] + z * camera.rays(uv)[:, 2]
    # without distortion a ray's table z is linear in (u, v): no (M, 3) rays for 70k pixels
    R = camera.T_table_from_camera
    rz = (R[2, 0] / camera.fx) * (u - camera.cx) + (R[2, 1] / camera.fy) * (
        v - camera.cy) + R[2, 2]
    return camera.origin[2] + z * rz


class ClassicalSegmenter:
    """Lab distance from the table + Otsu (or HSV range), depth gating, length-matched pieces."""

    name = "classical"

    def __init__(self, profile: PerceptionProfile) -> None:
        self.profile = profile
        self.spec = profile.segmentation

    # -- colour evidence --------------------------------------------------------------------
    def _foreground(self, color: np.ndarray, lab: np.ndarray | None = None
                    ) -> tuple[np.ndarray, float, dict[str, Any]]:
        """Foreground mask, Otsu separability and info; `lab` is colour's uint8 CIE Lab if known.

        Distances are looked up per channel in a 256-entry table (cv2.LUT on the uint8 Lab image)
        instead of float32 subtract/multiply passes over the whole frame: the same values, ~9x
        less time (the largest per-frame cost of ingest, issue 22).
        """
        cv2 = _cv2()
        spec = self.spec
        if spec.method == "hsv_range":
            hsv = cv2.cvtColor(color, cv2.COLOR_RGB2HSV)
            lo, hi = np.asarray(spec.hsv_lower), np.asarray(spec.hsv_upper)
            if lo[0] <= hi[0]:
                fg = cv2.inRange(hsv, lo, hi) > 0
            else:  # hue range wrapping through red
                fg = (cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]])) > 0) | (
                    cv2.inRange(hsv, np.array([0, lo[1], lo[2]]), hi) > 0)
            return fg, 1.0, {"method": "hsv_range"}
        if lab is None:
            lab = cv2.cvtColor(color, cv2.COLOR_RGB2LAB)
        if spec.table_color is not None:
            px = np.uint8([[list(spec.table_color)]])
            table = cv2.cvtColor(px, cv2.COLOR_RGB2LAB).astype(np.float32)[0, 0]
        else:  # the dominant colour: the rope covers a few percent of the frame
            table = _image_channel_median(_every_fourth(lab)).astype(np.float32)
        dist = _lab_distance(lab, table, np.ones(3, np.float32))
        if spec.blur_px > 0:
            dist = cv2.GaussianBlur(dist, (0, 0), spec.blur_px)
        d8 = cv2.convertScaleAbs(dist)  # saturates at 255
        thr, binary = cv2.threshold(d8, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        fg = binary.view(bool)  # 0/1 bytes: the mask itself, no comparison pass
        rope_lab = self._rope_lab()
        if rope_lab is not None:
            # the profile's rope.color: keep pixels within half the rope-table colour separation
            # of it (lightness weighed down: shading across the tube changes L, hardly chroma)
            w = np.array([0.09, 1.0, 1.0], np.float32)  # squared weights (0.3 on L)
            d_rope = _lab_distance(lab, rope_lab, w)
            if spec.blur_px > 0:
                d_rope = cv2.GaussianBlur(d_rope, (0, 0), spec.blur_px)
            sep = float(np.sqrt((((table - rope_lab) ** 2) * w).sum()))
            fg &= d_rope < max(0.5 * sep, 12.0)
        # Otsu's separability from the histogram: between-class over total variance
        hist = cv2.calcHist([d8], [0], None, [256], [0, 256]).ravel().astype(np.float64)
        levels = np.arange(256.0)
        total_n = hist.sum()
        mean = (hist * levels).sum() / total_n
        var = (hist * (levels - mean) ** 2).sum() / total_n or 1e-9
        hi = levels > thr
        w1 = hist[hi].sum() / total_n
        if 0 < w1 < 1:
            m1 = (hist[hi] * levels[hi]).sum() / hist[hi].sum()
            m0 = (hist[~hi] * levels[~hi]).sum() / hist[~hi].sum()
            eta = w1 * (1 - w1) * (m1 - m0) ** 2 / var
        else:
            eta = 0.0
        return fg, float(np.clip(eta, 0, 1)), {"method": "lab_otsu", "threshold": float(thr),
                                               "table_lab": table.tolist()}

    def _rope_lab(self) -> np.ndarray | None:
        """CIE Lab of the profile's `rope.color` (RGB), None when it is to be learnt."""
        rgb = self.profile.rope.color
        if rgb is None:
            return None
        px = np.uint8([[list(rgb)]])
        return _cv2().cvtColor(px, _cv2().COLOR_RGB2LAB).astype(np.float32)[0, 0]

    def _drop_other_colours(self, color: np.ndarray, fg: np.ndarray, info: dict,
                            expected_width_px: float = 0.0, lab: np.ndarray | None = None
                            ) -> np.ndarray:
        """Remove wide blobs of foreground whose colour is not the rope's (a gripper, a tool).

        The rope's colour is learnt from the thin parts of the foreground (a rope is thin, a
        gripper is not); pixels of the wide parts far from that colour are dropped, so crossings
        (wide but rope-coloured), glints and shading along the rope stay.
        """
        cv2 = _cv2()
        fg8 = fg.view(np.uint8) if fg.dtype == np.bool_ else fg.astype(np.uint8)
        if cv2.countNonZero(fg8) < 50:
            return fg
        c0, r0, bw, bh = cv2.boundingRect(fg8)
        r1, c1 = r0 + bh, c0 + bw
        sub = fg8[r0:r1, c0:c1].copy()
        dt, dt_max = _chamfer(sub)
        # no pixel deep enough for the kernel to fit: the erosion would be empty. The kernel is
        # at least the expected width's (_outside_distance grows with r), so a thin mask is
        # known to pass before its ridge width is measured
        if dt_max < CHAMFER_BOUND * _outside_distance(
                max(2, int(round(0.9 * 0.8 * expected_width_px)))):
            return fg
        width = max(_ridge_width(dt), 0.8 * expected_width_px)
        r = max(2, int(round(0.9 * width)))
        if dt_max < CHAMFER_BOUND * _outside_distance(r):
            return fg
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
        core = cv2.erode(sub, k)  # the opening, erode then dilate, stopped where it is empty
        if not cv2.countNonZero(core):
            return fg
        wide = cv2.dilate(core, k).astype(bool)
        box = (slice(r0, r1), slice(c0, c1))
        lab = cv2.cvtColor(color[box], cv2.COLOR_RGB2LAB) if lab is None else lab[box]
        # lightness varies with shading across the tube, chroma much less: weigh L down
        thin = sub.astype(bool) & ~wide
        known = self._rope_lab()
        if known is not None:  # the profile says the rope's colour: nothing to learn
            rope_lab = known
        elif thin.sum() < 50:
            return fg
        else:
            rope_lab = _channel_median(lab[thin]).astype(np.float32)
        if not thin.any():
            thin = sub.astype(bool)
        d = _lab_distance(lab, rope_lab, np.array([0.09, 1.0, 1.0], np.float32))
        dt = d[thin]
        thr = max(12.0, float(median(dt)) + 4.0 * 1.4826 * float(
            median(np.abs(dt - median(dt)))))
        drop = wide & (d > thr)
        if not drop.any():
            return fg
        drop = cv2.dilate(drop.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & (
            d > 0.75 * thr) & sub.astype(bool)
        info["rejected_by_colour"] = int(drop.sum())
        out = fg.copy()
        out[r0:r1, c0:c1] &= ~drop
        return out

    # -- the whole backend ------------------------------------------------------------------
    def segment(
        self, color: np.ndarray, depth: np.ndarray | None = None,
        camera: CameraModel | None = None,
    ) -> Segmentation:
        """The rope mask of a frame, in the frame's own pixels.

        An image whose long side exceeds the profile's `budget.working_size_px` is segmented
        downscaled and its mask scaled back: a photo's path (no `Perceiver`, which shrinks the
        frame itself) then costs what a working-size frame costs, not 12 Mpx of passes (a
        4000 x 3000 photo overshot 1 s here, issue 37). Frames at or below that size are
        segmented as they are."""
        from dlo_data.perception.budget import working_scale

        if isinstance(color, np.ndarray) and color.ndim == 3:
            scale = working_scale(color.shape[0], color.shape[1],
                                  self.profile.budget.working_size_px)
            if scale < 1.0:
                return self._segment_downscaled(color, depth, camera, scale)
        return self._segment(color, depth, camera)

    def _segment_downscaled(self, color: np.ndarray, depth: np.ndarray | None,
                            camera: CameraModel | None, scale: float) -> Segmentation:
        """`_segment` at the working size (colour by area, depth by nearest: no mixed depths,
        the camera resized with them), the mask back at full size by nearest neighbour (the
        same 8-connected pieces)."""
        cv2 = _cv2()
        H, W = color.shape[:2]
        w, h = max(int(round(W * scale)), 1), max(int(round(H * scale)), 1)
        small = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
        # depth of another size is not this image's (the Perceiver refuses such a frame)
        depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST) \
            if depth is not None and getattr(depth, "shape", None) == (H, W) else None
        if camera is not None and (camera.width, camera.height) == (W, H):
            camera = camera.resized(w, h)
        elif camera is not None:
            camera, depth = None, None  # a camera of another size cannot place these pixels
        seg = self._segment(small, depth, camera)
        mask = cv2.resize(seg.mask.view(np.uint8), (W, H),
                          interpolation=cv2.INTER_NEAREST).view(bool)
        bx, by, bw, bh = cv2.boundingRect(mask.view(np.uint8))
        seg.info["working_scale"] = float(scale)
        return Segmentation(mask=mask, score=seg.score, backend=seg.backend,
                            n_components=seg.n_components,
                            area_px=int(cv2.countNonZero(mask.view(np.uint8))), info=seg.info,
                            box=(int(bx), int(by), int(bw), int(bh)), pieces=seg.pieces)

    def _segment(
        self, color: np.ndarray, depth: np.ndarray | None = None,
        camera: CameraModel | None = None,
    ) -> Segmentation:
        cv2 = _cv2()
        spec, rope = self.spec, self.profile.rope
        lab = cv2.cvtColor(color, cv2.COLOR_RGB2LAB) if spec.method == "lab_otsu" else None
        fg, separability, info = self._foreground(color, lab)
        if depth is not None and camera is not None:
            # height above the table is the first cue where depth exists: texture, stains and
            # grain lie in the table's plane, a rope of radius r rises r..2r above it
            d_med = cv2.medianBlur(depth, 3) if depth.dtype == np.uint16 else depth
            # the foreground's pixels with valid depth, raster order: gathered from the few
            # foreground pixels instead of two more passes over the frame
            at = np.flatnonzero(fg)
            counts = d_med.reshape(-1)[at]
            valid = counts > 0
            at, counts = at[valid], counts[valid]
            if len(at):
                v, u = np.divmod(at, fg.shape[1])
                h = _height_at(u, v, counts, camera)
                off = (h < spec.min_height_m) | (h > spec.max_height_m)
                flat_m = min(spec.table_flat_m, 0.5 * rope.radius_m)
                flat = ~off & (h < flat_m) if flat_m > 0 else np.zeros_like(off)
                fg.reshape(-1)[at[off | flat]] = False
                info["rejected_by_height"] = int(off.sum())
                info["rejected_as_flat"] = int(flat.sum())
        m = fg.view(np.uint8)  # 0/1 bytes: the bool mask as OpenCV's uint8, no copy
        if spec.open_px > 0:  # before the colour filter: it learns from thin parts, not specks
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * spec.open_px + 1,) * 2)
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
        if spec.rope_color_filter and spec.method == "lab_otsu":
            expected = 0.0
            if camera is not None:
                expected = 2 * rope.radius_m / camera.metres_per_pixel()
            m = self._drop_other_colours(color, m.view(bool), info, expected,
                                         lab).view(np.uint8)
        if spec.close_px > 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * spec.close_px + 1,) * 2)
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k)
        # components of the foreground's box only (the same pieces, less to label)
        bx, by, bw, bh = cv2.boundingRect(m)
        if bw == 0 or bh == 0:
            bx, by, bw, bh = 0, 0, m.shape[1], m.shape[0]
        n, labels, stats, _ = connected_components(m[by:by + bh, bx:bx + bw], 8)
        stats = stats.copy()
        stats[:, 0] += bx
        stats[:, 1] += by
        areas = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
        # length of a piece ~ area / rope width, in metres when the camera says how big a pixel is
        if camera is not None and rope.length_m > 0:
            mpp = camera.metres_per_pixel()
            lengths = areas * mpp * mpp / (2 * rope.radius_m)
            target: float | None = rope.length_m
            min_piece = spec.min_piece_m
        else:
            lengths, target = areas, None
            min_piece = 0.25 * float(areas.max()) if len(areas) else 0.0
        order = np.argsort(-lengths)
        keep: list[int] = []
        total = 0.0
        for i in order:
            if lengths[i] < min_piece and keep:
                break
            worse = target is not None and abs(total + lengths[i] - target) >= abs(total - target)
            if keep and worse:
                continue
            keep.append(int(i))
            total += float(lengths[i])
        mask = np.zeros(fg.shape, bool)
        box = (0, 0, 0, 0)
        if keep:
            st = stats[np.asarray(keep) + 1]
            c0, r0 = st[:, 0].min(), st[:, 1].min()
            c1 = (st[:, 0] + st[:, 2]).max()
            r1 = (st[:, 1] + st[:, 3]).max()
            lab_box = labels[r0 - by:r1 - by, c0 - bx:c1 - bx]
            sub = (lab_box == keep[0] + 1) if len(keep) == 1 else \
                np.isin(lab_box, np.asarray(keep) + 1)
            # glints only: a small loop of rope leaves a hole of a few widths squared
            mask[r0:r1, c0:c1] = _fill_small_holes(
                sub, max_area=lambda: int(0.3 * _width_px(sub) ** 2 + 2))
            # the kept pieces' box; filling holes inside them neither grows it nor joins them
            box = (int(c0), int(r0), int(c1 - c0), int(r1 - r0))
        length_match = 1.0
        if target:
            length_match = float(np.exp(-abs(total / target - 1) / 0.25))
        # pieces each about a whole rope long: several ropes in view (the length match keeps one)
        whole = int(((lengths > 0.65 * target) & (lengths < 1.5 * target)).sum()) if target else 0
        info.update(pieces=len(keep), est_length=total, whole_rope_pieces=whole)
        return Segmentation(
            mask=mask, score=float(separability * length_match), backend=self.name,
            n_components=int(n - 1), area_px=int(cv2.countNonZero(mask.view(np.uint8))),
            info=info, box=box, pieces=len(keep),
        )


def connected_components(mask8: np.ndarray, connectivity: int):
    """cv2.connectedComponentsWithStats with the block-based BBDT algorithm where OpenCV has it:
    the same labels and stats (checked), ~3x faster than the default on speckled masks."""
    cv2 = _cv2()
    algo = getattr(cv2, "CCL_BBDT", None)
    if algo is None or not hasattr(cv2, "connectedComponentsWithStatsWithAlgorithm"):
        return cv2.connectedComponentsWithStats(mask8, connectivity=connectivity)
    return cv2.connectedComponentsWithStatsWithAlgorithm(mask8, connectivity, cv2.CV_32S, algo)


def count_components(mask8: np.ndarray, connectivity: int) -> int:
    """How many foreground pieces a uint8 mask has: the labelling of `connected_components`
    without its per-piece statistics (a fraction of the time where only the count matters)."""
    cv2 = _cv2()
    algo = getattr(cv2, "CCL_BBDT", None)
    if algo is None or not hasattr(cv2, "connectedComponentsWithAlgorithm"):
        return int(cv2.connectedComponents(mask8, connectivity=connectivity)[0]) - 1
    return int(cv2.connectedComponentsWithAlgorithm(mask8, connectivity, cv2.CV_32S, algo)[0]) - 1


def _every_fourth(img: np.ndarray) -> np.ndarray:
    """img[::4, ::4], contiguous. Where both sides divide by 4 by cv2.resize INTER_NEAREST,
    which samples source pixel 4 x exactly there (x * (W / w) with W / w = 4.0): the same
    pixels at a quarter of NumPy's strided 3-byte copy."""
    h, w = img.shape[:2]
    if h % 4 or w % 4 or h < 4 or w < 4:
        return np.ascontiguousarray(img[::4, ::4])
    return _cv2().resize(img, (w // 4, h // 4), interpolation=_cv2().INTER_NEAREST)


def _channel_median(values: np.ndarray) -> np.ndarray:
    """Per-channel median of (M, C) uint8 values from their histograms (= np.median, ~3x faster)."""
    n = len(values)
    return np.array([_histogram_median(np.bincount(values[:, c], minlength=256), n)
                     for c in range(values.shape[1])], np.float64)


def _histogram_median(hist: np.ndarray, n: int) -> float:
    """np.median of n uint8 values from their 256-bin histogram: the mean of the two middle
    values' levels (the same one for odd n)."""
    cum = np.cumsum(hist)
    return 0.5 * float(np.searchsorted(cum, (n - 1) // 2 + 1) + np.searchsorted(cum, n // 2 + 1))


def _image_channel_median(img: np.ndarray) -> np.ndarray:
    """`_channel_median` of an (H, W, C) uint8 image's pixels, the histograms by cv2.calcHist
    on the contiguous image (no (H*W, C) copy, no strided bincount); counts in float64."""
    cv2 = _cv2()
    img = np.ascontiguousarray(img)
    n = img.shape[0] * img.shape[1]
    return np.array([_histogram_median(cv2.calcHist([img], [c], None, [256], [0, 256]).ravel()
                                       .astype(np.float64), n)
                     for c in range(img.shape[2])], np.float64)


def _lab_distance(lab: np.ndarray, ref: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(H, W) float32 sqrt(sum_c weights_c * (lab_c - ref_c)^2) of a uint8 Lab image.

    Each channel's squared, weighted difference takes 256 values: one cv2.LUT pass gives them,
    one cv2.transform sums the channels (no float copy of the image).

    Unit weights and a whole-number reference (the table's median colour, nearly always) take
    a faster path: cv2.absdiff on uint8, squares by cv2.multiply into float32. Every square
    and sum there is a whole number below 2^24, exact in float32 whatever the order of
    summation, so the distances are bit-identical to the LUT's (a 3-channel float cv2.LUT is
    a scalar loop: 1.3 of 1.4 ms at 640x480; this path takes 0.4 ms).
    """
    cv2 = _cv2()
    ref64 = np.asarray(ref, np.float64)
    if lab.shape[-1] == 3 and np.all(np.asarray(weights) == 1) and np.all(
            ref64 == np.round(ref64)) and np.all((ref64 >= 0) & (ref64 <= 255)):
        diff = cv2.absdiff(np.ascontiguousarray(lab), (*ref64.tolist(), 0.0))
        sq = cv2.multiply(diff, diff, dtype=cv2.CV_32F)
        return cv2.sqrt(cv2.transform(sq, np.ones((1, 3), np.float32))).reshape(lab.shape[:2])
    levels = np.arange(256, dtype=np.float32)[:, None]
    ref32 = np.asarray(ref, np.float32)[None, :]
    lut = (np.asarray(weights, np.float32)[None, :] * np.square(levels - ref32))[None]
    sq = cv2.LUT(np.ascontiguousarray(lab), np.ascontiguousarray(lut, np.float32))
    return cv2.sqrt(cv2.transform(sq, np.ones((1, 3), np.float32))).reshape(lab.shape[:2])


def _width_px(mask: np.ndarray) -> float:
    """Typical rope width in pixels: twice the median distance-transform value on the ridge."""
    if not mask.any():
        return 0.0
    return _ridge_width(_chamfer(mask)[0])


def _chamfer(mask: np.ndarray) -> tuple[np.ndarray, float]:
    """OpenCV's 3x3 chamfer distance transform of a mask (the image's outside counts as
    foreground, as in cv2.erode) and its largest value."""
    cv2 = _cv2()
    m8 = mask.view(np.uint8) if mask.dtype == np.bool_ else \
        mask if mask.dtype == np.uint8 else mask.astype(np.uint8)
    dt = cv2.distanceTransform(m8, cv2.DIST_L2, 3)
    return dt, float(cv2.minMaxLoc(dt)[1])


def _ridge_width(dt: np.ndarray) -> float:
    """Twice the median distance on the ridge (local maxima) of a distance transform."""
    cv2 = _cv2()
    ridge = dt[(dt >= cv2.dilate(dt, np.ones((3, 3), np.uint8)) - 1e-6) & (dt > 0)]
    return float(2 * median(ridge)) if len(ridge) else 0.0


# A kernel fits around a pixel only if the nearest background pixel lies outside the kernel, at
# least `_outside_distance(r)` away (Euclidean). OpenCV's 3x3 chamfer distance is >= 0.955 times
# the Euclidean one (its axial step; the diagonal step 1.3693 is 0.968 x sqrt 2), so a pixel
# whose chamfer distance is below 0.955 x that cannot hold the kernel: the erosion is empty and
# need not be run (0.99: a margin for the float32 sums of the transform).
CHAMFER_BOUND = 0.99 * 0.955


@lru_cache(maxsize=64)
def _outside_distance(r: int) -> float:
    """Least Euclidean length of an offset outside the (2r+1)^2 ellipse kernel of OpenCV
    (just above r: r + 0.001 to r + 0.24 for r = 2..400, growing with r; tests check it)."""
    k = _cv2().getStructuringElement(_cv2().MORPH_ELLIPSE, (2 * r + 1,) * 2)
    dy, dx = np.nonzero(k == 0)
    inside_box = np.hypot(dy - r, dx - r).min() if len(dy) else np.inf
    return float(min(inside_box, r + 1))


def _fill_small_holes(mask: np.ndarray, max_area: int | Callable[[], int]) -> np.ndarray:
    """Fill holes (specular glints, texture) smaller than max_area, never the inside of a loop.

    The background 4-connected to the border is flood-filled away first; what is left are the
    holes, labelled only when there are any (most rope masks have none: one fill pass instead of
    labelling the whole inverted box). `max_area` may be a function, called only then (the
    rope width it is made of costs a distance transform)."""
    cv2 = _cv2()
    h, w = mask.shape
    holes = np.ones((h + 2, w + 2), np.uint8)  # outside = one background
    holes[1:-1, 1:-1] = ~mask
    cv2.floodFill(holes, None, (0, 0), 0, flags=4)
    holes = holes[1:-1, 1:-1]
    if not cv2.countNonZero(holes):
        return mask
    if callable(max_area):
        max_area = max_area()
    n, labels, stats, _ = connected_components(np.ascontiguousarray(holes), 4)
    small = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] <= max_area)
    small = small[small != 0]
    if not len(small):
        return mask
    return mask | np.isin(labels, small)
