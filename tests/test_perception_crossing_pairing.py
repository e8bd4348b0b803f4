"""Crossings resolved by depth as well as bending, and the frames that must not be stored
(issue 37, item 1).

At a junction the tracer pairs branches by least bending; a crossing whose pairings bend alike
(a shallow X, strands that curve through it) was read the wrong way round and stored `ok`. The
upper strand of a crossing lies one diameter higher on both sides, so the measured level of each
branch a little way out says which two branches are one strand (`centreline._level_cost`). What
the tracer still cannot read with confidence (a loop too tight to trace through its junction,
two crossings merged into one junction) is rejected (crossings.py), never stored.
"""

from __future__ import annotations

import numpy as np
import pytest

from dlo_data.perception import centreline as cl
from dlo_data.perception import skeleton_graph as sg
from dlo_data.perception.crossings import (
    box_heights,
    check_crossings,
    merged_crossings,
    surface_radii,
)

pytest.importorskip("cv2")

R = 0.005  # rope radius (m)
W = 8.0  # rope width (px)


def _star(angles_deg: list[float], levels: list[float] | None) -> sg.SkeletonGraph:
    """One junction at (100, 100) and four straight 40 px branches leaving it at the given
    angles (row, col pixels) to free ends; `levels`: each branch's measured height in radii
    (None: no depth)."""
    c = np.array([100.0, 100.0])
    nodes = {1: sg.Node(c.copy(), True, [(100, 100)])}
    branches = {}
    height = None if levels is None else np.full((200, 200), np.nan, np.float32)
    for k, a in enumerate(np.radians(angles_deg)):
        d = np.array([np.sin(a), np.cos(a)])
        pix = c + np.arange(0, 41)[:, None] * d
        nodes[k + 2] = sg.Node(pix[-1].copy(), False, [tuple(np.round(pix[-1]).astype(int))])
        branches[k + 1] = sg.Branch(pix, 1, k + 2, sg._length(pix))
        if height is not None:
            rc = np.round(pix[1:]).astype(int)
            height[rc[:, 0], rc[:, 1]] = levels[k]
    g = sg.SkeletonGraph(nodes, branches, W, 4, 1)
    g.height = height
    return g


def _pairs(g: sg.SkeletonGraph) -> set[frozenset[int]]:
    best = cl._node_options(g, 1, max(1.5 * W, 6.0), 8)[0]
    return {frozenset((a[0], b[0])) for a, b in best[1]}


# two strands meeting at a shallow angle: branches 1 (0 deg) and 2 (170 deg) bend least as a
# pair, 3 (15 deg) with 4 (190 deg); the other through-pairing bends 35 deg in all
ANGLES = [0.0, 170.0, 15.0, 190.0]


def test_bending_alone_pairs_the_straightest_branches():
    assert _pairs(_star(ANGLES, None)) == {frozenset((1, 2)), frozenset((3, 4))}
    flat = _star(ANGLES, [2.0, 2.0, 2.0, 2.0])  # depth, but every branch lies flat
    assert _pairs(flat) == {frozenset((1, 2)), frozenset((3, 4))}


def test_depth_joins_the_upper_strands_two_sides():
    """Branches 1 and 4 stand a diameter higher (4 r) than 2 and 3 (2 r): they are the upper
    strand, whatever bends a little less."""
    g = _star(ANGLES, [4.0, 2.0, 2.0, 4.0])
    assert _pairs(g) == {frozenset((1, 4)), frozenset((2, 3))}


def test_depth_noise_within_tolerance_does_not_overrule_bending():
    g = _star(ANGLES, [2.3, 2.0, 2.0, 2.3])  # 0.3 r: within DEPTH_TOL
    assert _pairs(g) == {frozenset((1, 2)), frozenset((3, 4))}


def test_a_shared_stretch_has_no_level():
    """A short branch between two junctions (the two Y's of a shallow crossing) carries both
    strands: its level (the upper strand's) says nothing about the pairing."""
    g = _star(ANGLES, [4.0, 2.0, 2.0, 4.0])
    g.nodes[2].junction = True  # branch 1 now joins two junctions, 40 px < SHARED_WIDTHS * W
    assert np.isnan(cl._half_level(g, (1, 0)))
    assert np.isfinite(cl._half_level(g, (2, 0)))


def test_level_cost_is_capped_and_ignores_missing_depth():
    assert cl._level_cost(2.0, np.nan) == 0.0
    assert cl._level_cost(2.0, 2.0 + cl.DEPTH_TOL) == 0.0
    assert cl._level_cost(0.0, 100.0) == pytest.approx(cl.DEPTH_WEIGHT * cl.DEPTH_CAP)


def test_surface_radii_is_nan_off_the_mask():
    from dlo_data.perception.camera import CameraModel

    cam = CameraModel.preset("d435", height_m=0.70)
    mask = np.zeros((cam.height, cam.width), bool)
    mask[236:245, 100:540] = True
    top = np.where(mask, 2 * R, 0.0)
    depth = np.round((0.70 - top) / cam.depth_scale).astype(np.uint16)
    h = surface_radii(box_heights(depth, cam, mask), mask, R)
    assert h.shape == mask.shape and np.isnan(h[~mask]).all()
    assert np.nanmedian(h[mask]) == pytest.approx(2.0, abs=0.2)


def _loop(n_loop_px: int) -> np.ndarray:
    """A chain (1 px apart) that runs right, turns a square loop of about n_loop_px and
    crosses its own first run at right angles."""
    side = n_loop_px // 4
    corners = np.array([[100, 100], [200 + side, 100], [200 + side, 100 + side],
                        [200, 100 + side], [200, 0]], float)
    pts = [np.linspace(a, b, int(np.hypot(*(b - a))), endpoint=False)
           for a, b in zip(corners[:-1], corners[1:])]
    return np.concatenate(pts + [corners[-1:]])


@pytest.mark.parametrize("loop_widths, tight", [(4.0, True), (12.0, False)])
def test_a_loop_too_tight_to_trace_is_doubtful(loop_widths, tight):
    """Raised where it crosses (so the other checks pass): only the loop's size decides."""
    uv = _loop(int(loop_widths * W))
    h = np.full(len(uv), 4 * R)  # every height a strand on top: no level change anywhere
    rep = check_crossings(uv, h, W, R)
    assert rep.n_crossings == 1
    assert any("loop of" in p for p in rep.problems) == tight, rep.problems


def test_crossings_merged_into_one_junction():
    assert merged_crossings(2, 2, 0) == "" and merged_crossings(2, 0, 2) == ""
    assert "merged" in merged_crossings(3, 2, 2)
    assert merged_crossings(0, 0, 0) == ""


def test_a_chain_end_at_a_junction_reaches_the_end_cap():
    """A rope end lying along another strand just past a crossing has no skeleton branch of
    its own: the chain stops at the junction, 3 widths short of the end cap. The march along
    the end's tangent reaches the cap (a half width inside the mask's end)."""
    mask = np.zeros((60, 200), bool)
    mask[26:34, 20:150] = True  # rows 26-33: a horizontal rope 8 px wide ending at column 149
    chain = np.column_stack([np.full(91, 29.5), np.arange(120.0, 29.0, -1.0)])  # (row, col)
    free = cl._extend_end(chain, mask, 0.5 * W, 2 * W, widths=2.0)
    junction = cl._extend_end(chain, mask, 0.5 * W, 2 * W, widths=cl.JUNCTION_END_WIDTHS)
    assert len(free) == 0 or free[0][1] < 140  # 2 widths (+2 px) stop short of the cap
    assert junction[0][1] == pytest.approx(149.5 - 0.5 * W, abs=1.0)


def test_a_passage_through_a_junction_follows_the_strand_not_the_centre():
    """Two crossings merged into one junction: its centre lies 6 px off the strand passing
    through, and the chain walked through the centre (a 6 px kink). Redrawn from where the
    strand leaves the junction's pixels along its tangents, it runs along the strand again;
    the chain's ends and the points outside the junction stay as they were."""
    row = 50.0
    cols = np.arange(0.0, 201.0)
    centre = np.array([row + 6.0, 100.0])
    node_px = [(int(row) + dr, 100 + dc) for dr in range(0, 13, 3) for dc in (-4, 0, 4)]
    nodes = {1: sg.Node(centre, True, node_px)}
    g = sg.SkeletonGraph(nodes, {}, W, 2, 1)
    pts = np.column_stack([np.full(len(cols), row), cols])
    near = np.abs(cols - 100) <= 6
    pts[near, 0] = row + 6.0 * (1 - np.abs(cols[near] - 100) / 6)  # through the centre
    tags = np.where(np.abs(cols - 100) <= 3, 1, -1)
    new, new_tags = cl._redraw_passages(g, pts, tags)
    assert np.abs(new[:, 0] - row).max() < 1.0, np.abs(new[:, 0] - row).max()
    assert np.array_equal(new[:10], pts[:10]) and np.array_equal(new[-10:], pts[-10:])
    assert len(new) == len(new_tags) and (new_tags == 1).any()
    end_run = np.where(np.arange(len(cols)) < 3, 1, -1)  # a run at the chain's end: kept
    same, _ = cl._redraw_passages(g, pts, end_run)
    assert np.array_equal(same, pts)


def test_crossing_frames_are_stored_right_or_not_at_all():
    """12 rendered frames of the crossing set (seed 2, every one with 1-3 self-crossings):
    none stored (ok or warn) with a point > 20 mm off, and at least 5 stored within 20 mm
    (main at 2570326: frame 7 stored `ok` 27 mm off, 3 stored right; this branch: 0 and 6)."""
    from dlo_data.perception.evaluation import evaluate_robustness

    r = evaluate_robustness(12, seed=2, source="crossings")
    assert all(t["crossings"] > 0 for t in r.tags)
    assert int(r.stored_wrong().sum()) == 0, [
        (i, r.status[i], float(r.errors_m[i].max())) for i in np.flatnonzero(r.stored_wrong())]
    assert int(r.stored_right().sum()) >= 5
