"""Centreline: skeleton graph, spur pruning, crossing resolution, end order across frames."""

from __future__ import annotations

import numpy as np
import pytest

from dlo_data.perception import CameraModel, Perceiver, trace_centreline
from dlo_data.perception.render import Scene, render
from dlo_data.perception.resample import orient, resample

pytest.importorskip("cv2")
pytest.importorskip("skimage")


def _draw(points_uv: np.ndarray, shape=(300, 400), width: int = 9) -> np.ndarray:
    import cv2

    m = np.zeros(shape, np.uint8)
    cv2.polylines(m, [np.round(points_uv).astype(np.int32)], False, 1, width)
    return m.astype(bool)


def test_straight_rope_is_one_chain_end_to_end():
    pts = np.column_stack([np.linspace(50, 350, 100), np.full(100, 150.0)])
    line = trace_centreline(_draw(pts))
    assert line.ok and line.n_endpoints == 2 and line.n_junctions == 0
    assert abs(line.length_px - 300) < 4  # ends extended to the cap centres
    assert np.abs(line.points[:, 1] - 150).max() < 0.8


def test_ragged_edge_spurs_are_pruned():
    pts = np.column_stack([np.linspace(50, 350, 100), np.full(100, 150.0)])
    m = _draw(pts)
    m[155:160, 200:203] = True  # a bump on the silhouette makes a skeleton spur
    m[140:146, 120:122] = True
    line = trace_centreline(m)
    assert line.ok and line.n_junctions == 0 and line.n_endpoints == 2


def test_self_crossing_is_traversed_through_the_crossing():
    th = np.linspace(0, 2 * np.pi, 400)
    # a prolate trochoid: a line with one loop, crossing itself once
    pts = np.column_stack([110 + 30 * th + 70 * np.sin(th), 150 + 70 * np.cos(th)])
    from dlo_data.perception.synthetic import _segment_crossings

    assert _segment_crossings(pts), "test shape must self-cross"
    line = trace_centreline(_draw(pts))
    assert line.ok and line.n_crossings >= 1 and line.coverage > 0.99
    # order-invariant: the chain follows the drawn path, not a shortcut at the crossing
    est = resample(line.points, 50)
    ref = resample(pts, 50)
    err = min(np.abs(est - ref).max(), np.abs(est[::-1] - ref).max())
    assert err < 4.0


def test_end_order_follows_previous_frame():
    a = np.column_stack([np.linspace(0, 0.69, 70), np.zeros(70), np.full(70, 0.005)])
    flipped, did = orient(a[::-1].copy(), previous=a)
    assert did and np.allclose(flipped, a)
    same, did = orient(a + 0.002, previous=a)
    assert not did


def test_consistent_end_order_over_an_episode():
    """A rope sliding along x between frames keeps its first point at the same end."""
    cam = CameraModel.preset("d435")
    perceiver = Perceiver("default")
    base = np.column_stack([np.linspace(-0.2, 0.2, 70), 0.1 * np.sin(np.linspace(0, 3, 70)),
                            np.full(70, 0.005)])
    base = resample(base, 70)
    prev = None
    firsts = []
    for k in range(4):
        state = base.copy()
        state[:, 0] -= 0.01 * k
        f = render(state[::-1] if k % 2 else state, cam, Scene(), seed=k)  # truth order flips
        res = perceiver.perceive(f.color, f.depth, cam, previous=prev, frame=k)
        prev = res.points
        firsts.append(res.points[0].copy())
    steps = np.linalg.norm(np.diff(np.asarray(firsts), axis=0), axis=1)
    assert steps.max() < 0.03  # never jumps to the other end (0.4 m away)


def test_pieces_cut_by_an_occluder_are_joined_in_order():
    pts = np.column_stack([np.linspace(40, 360, 120), 150 + 40 * np.sin(np.linspace(0, 3, 120))])
    m = _draw(pts)
    m[:, 190:215] = False  # something lies across the rope
    line = trace_centreline(m)
    assert line.ok and "joined" in line.reason
    assert (line.node_of_point == -2).sum() >= 20  # the bridged stretch is marked
    est, ref = resample(line.points, 60), resample(pts, 60)
    err = min(np.abs(est - ref).max(), np.abs(est[::-1] - ref).max())
    assert err < 6.0


def test_gripper_occluding_a_lifted_rope():
    """A gripper holding the rope up: its blob is cut out, the pieces are bridged, the held
    stretch takes its height from the measured depth on either side."""
    from dlo_data.perception.render import Gripper
    from dlo_data.perception.resample import point_errors

    cam = CameraModel.preset("d435")
    s = np.linspace(0, 0.69, 70)
    state = np.column_stack([s - 0.345, 0.05 * np.sin(6 * s), np.full(70, 0.005)])
    state[:, 2] += 0.04 * np.clip(1 - np.abs(s - 0.3) / 0.15, 0, 1) ** 2
    state = resample(state, 70)
    held = (Gripper(tuple(state[30]), yaw=0.3),)
    f = render(state, cam, Scene(), grippers=held, seed=4)
    res = Perceiver("default").perceive(f.color, f.depth, cam)
    err = point_errors(res.points.astype(float), state)
    assert res.quality.traversed and res.quality.status != "fail", res.quality.reason
    assert np.median(err) < 0.003 and err.max() < 0.02


def test_joined_pieces_keep_their_crossing_nodes_apart():
    """Each piece numbers its graph nodes from 0; after the join no two pieces share a node id,
    so a crossing in one piece is never paired with a crossing in another."""
    from dlo_data.perception.centreline import BRIDGED, Centreline, CentrelineSpec, _join

    def piece(x0: float) -> Centreline:
        pts = np.column_stack([np.arange(x0, x0 + 40.0), np.full(40, 100.0)])
        tags = np.full(40, -1)
        tags[10:13] = 0  # passes its own node 0 twice (a crossing)
        tags[25:28] = 0
        return Centreline(pts, True, 2, 1, 1, 1, 1.0, 8.0, tags, "")

    line = _join([piece(0.0), piece(45.0)], CentrelineSpec())
    tags = line.node_of_point
    assert (tags == BRIDGED).sum() > 0
    nodes = [set(tags[(tags >= 0) & (np.arange(len(tags)) < k)]) for k in (40, len(tags))]
    assert nodes[0] == {0} and nodes[1] == {0, 1}  # the second piece's node 0 became 1
    assert (tags == 0).sum() == 6 and (tags == 1).sum() == 6


@pytest.mark.parametrize("mirrored", [False, True])
def test_extended_chain_start_does_not_double_back(mirrored: bool):
    """A rope end the skeleton stops short of (a bulb: an aglet, a knot) is extended to its cap.
    The extension at the chain's first end must run cap -> skeleton, not double back (issue 22,
    point 2: the head was reversed twice, a hairpin that failed the spacing rule downstream)."""
    import cv2

    m = np.zeros((120, 320), np.uint8)
    cv2.line(m, (60, 60), (280, 60), 1, 10)
    cv2.circle(m, (60, 60), 16, 1, -1)
    if mirrored:
        m = m[:, ::-1].copy()
    line = trace_centreline(m.astype(bool))
    d = np.diff(line.points, axis=0)
    assert (np.einsum("ij,ij->i", d[1:], d[:-1]) > 0).all(), "the chain doubles back"
    ends = sorted(line.points[[0, -1], 0])
    bulb_cap = 60 - 16 + 5 if not mirrored else 319 - (60 - 16 + 5)
    assert min(abs(e - bulb_cap) for e in ends) < 2.5
    assert abs(line.length_px - (280 - 49)) < 4


def test_segment_holding_a_hidden_junction_keeps_all_its_branches():
    """A blob of skeleton pixels where four strands meet, none of them with crossing number 3
    (the pattern of mBEST S1 img006/img020): the walk used to follow one way through it and drop
    the other half of the rope, which was then reported traversed with coverage 1.0 (issue 22,
    point 5)."""
    import cv2

    from dlo_data.perception.skeleton_graph import build_graph

    blob = ["......#", "#....#.", ".##.#..", "...##..", "..###..", "..#..##", ".#....."]
    m = np.zeros((240, 240), np.uint8)
    c = 120
    for r, row in enumerate(blob):
        for k, ch in enumerate(row):
            if ch == "#":
                m[c + r - 3, c + k - 3] = 1
    arms = [((-3, 3), (-30, 30)), ((-2, -3), (-40, -110)), ((3, -2), (100, -100)),
            ((2, 3), (40, 110))]
    for (r0, c0), (r1, c1) in arms:
        cv2.line(m, (c + c0, c + r0), (c + c1, c + r1), 1, 1)
    loop = np.array([(-40, -110), (-110, -60), (-110, 80), (-40, 115), (40, 110)]) + c
    cv2.polylines(m, [loop[:, ::-1].astype(np.int32)], False, 1, 1)  # one rope, one crossing
    g = build_graph(m.astype(bool), 2.0, 3.0)
    held = sum(b.length for b in g.branches.values())
    assert g.lost_px == 0 and held > 0.95 * m.sum()
    line = trace_centreline(m.astype(bool))
    assert line.ok and line.n_crossings == 1
    assert line.coverage > 0.95 and line.length_px > 0.9 * m.sum()
