"""Real photos (read in place from ../shared/data, never copied): mask IoU and 2D traversal.

mBEST S1: 50 photos of a pink cable with self-crossings on black, with the authors' masks.
Floors: an earlier prototype measured Lab distance + Otsu at IoU median 0.975 (min 0.952) on these
images (docs/findings.md, 'Classical segmentation'); we assert median >= 0.96 and min >= 0.93, a
margin for JPEG/OpenCV differences but far above what a broken threshold gives (Otsu on saturation
alone: 0.25). Traversal end to end: the prototype's global pairing rule reached 99/100 on S1; we
assert >= 47/50 (94 %), on our own masks (end to end, no ground truth help). TrackDLO rope.png:
blue rope on a white table, no mask; the authors' HSV range is the reference, so IoU of the profile
(same range) must be ~1 and the parameter-free default must still reach 0.9 and traverse."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cv2")
pytest.importorskip("skimage")

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MBEST = DATA / "mbest_s1"
TRACKDLO = DATA / "trackdlo" / "rope.png"


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def mbest_results():
    if not MBEST.is_dir():
        pytest.skip(f"real photos not found at {MBEST}")
    from PIL import Image

    from dlo_data.perception import PerceptionProfile, load_color, make_segmenter, trace_centreline
    from dlo_data.perception.frames import load_depth  # noqa: F401  (same loaders ingest uses)

    prof = PerceptionProfile.load("mbest_pink")
    seg = make_segmenter(prof)
    rows = []
    for img in sorted(MBEST.glob("img*.jpg")):
        gt = np.asarray(Image.open(MBEST / img.name.replace("img", "mask").replace(".jpg", ".png")))
        s = seg.segment(load_color(img))
        line = trace_centreline(s.mask, prof.centreline)
        rows.append((img.name, _iou(s.mask, gt > 0), line.ok, line.n_crossings,
                     line.coverage, _true_coverage(line, gt > 0)))
    return rows


def _true_coverage(line, gt: np.ndarray) -> float:
    """Share of the authors' mask skeleton within a rope width of the traced chain."""
    from scipy.spatial import cKDTree
    from skimage.morphology import skeletonize

    v, u = np.nonzero(skeletonize(gt))
    if len(line.points) < 2:
        return 0.0
    d, _ = cKDTree(line.points).query(np.column_stack([u, v]))
    return float((d < max(line.width_px, 4.0)).mean())


def test_mbest_mask_iou(mbest_results):
    ious = np.array([r[1] for r in mbest_results])
    print(f"mBEST S1 ({len(ious)} photos): IoU median {np.median(ious):.3f}, min {ious.min():.3f}")
    assert len(ious) == 50
    assert np.median(ious) >= 0.96 and ious.min() >= 0.93


def test_mbest_traversal_end_to_end(mbest_results):
    ok = [r for r in mbest_results if r[2]]
    crossings = sum(r[3] for r in mbest_results)
    print(f"mBEST S1 traversal: {len(ok)}/{len(mbest_results)}, crossings resolved {crossings}")
    assert len(ok) >= 47
    assert crossings >= 50  # the set is all self-crossings: they must be found, not skipped


def test_mbest_ok_chains_cover_the_rope(mbest_results):
    """Every chain reported traversed with full coverage really covers >= 95 % of the rope
    (issue 22, point 5: img006 and img020 lost 7 % and 30 % at a hidden junction while reporting
    coverage 1.0; img66/76/86 of the full S1 set likewise)."""
    claimed = [r for r in mbest_results if r[2] and r[4] >= 0.97]
    short = [(r[0], round(r[5], 3)) for r in claimed if r[5] < 0.95]
    print(f"mBEST S1: {len(claimed)} chains claimed complete, true coverage min "
          f"{min(r[5] for r in claimed):.3f}")
    assert not short, f"chains reported complete but missing rope: {short}"
    for name in ("img006.jpg", "img020.jpg"):
        row = next(r for r in mbest_results if r[0] == name)
        assert row[5] >= 0.95, row


def test_trackdlo_blue_rope():
    if not TRACKDLO.exists():
        pytest.skip(f"real photo not found at {TRACKDLO}")
    import cv2

    from dlo_data.perception import PerceptionProfile, load_color, make_segmenter, trace_centreline

    img = load_color(TRACKDLO)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    ref = cv2.inRange(hsv, (90, 90, 30), (130, 255, 255)) > 0
    for name, floor in (("trackdlo_blue", 0.98), ("default", 0.90)):
        prof = PerceptionProfile.load(name)
        s = make_segmenter(prof).segment(img)
        line = trace_centreline(s.mask, prof.centreline)
        iou = _iou(s.mask, ref)
        print(f"trackdlo rope.png, profile {name}: IoU vs authors' HSV {iou:.3f}, "
              f"traversed {line.ok}, {line.length_px:.0f} px")
        assert iou >= floor and line.ok and line.n_endpoints == 2
