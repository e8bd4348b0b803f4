"""Bounded work per frame (issue 22, point 7): no scene may hang perception.

A junction of huge degree (clutter) is not enumerated, the crossing search's combination cap holds
where the count of combinations passes int64, and a large cluttered frame is downscaled and given
up on at its time budget (reported as a failed frame, never waited for).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from dlo_data.perception import CameraModel, Perceiver, PerceptionProfile
from dlo_data.perception.budget import Deadline
from dlo_data.perception.centreline import _resolve_once, resolve
from dlo_data.perception.profile import BudgetSpec, CentrelineSpec
from dlo_data.perception.skeleton_graph import Branch, Node, SkeletonGraph, build_graph

cv2 = pytest.importorskip("cv2")
pytest.importorskip("skimage")


def _hub(degree: int) -> SkeletonGraph:
    """A skeleton graph with one junction of `degree` straight branches to free ends."""
    nodes = {0: Node(np.array([300.0, 300.0]), True, [(300, 300)])}
    branches = {}
    for k in range(degree):
        a = 2 * np.pi * k / degree
        t = np.linspace(0, 250, 251)[:, None]
        pix = np.array([300.0, 300.0]) + t * np.array([np.sin(a), np.cos(a)])
        nodes[k + 1] = Node(pix[-1], False, [tuple(pix[-1].astype(int))])
        branches[k + 1] = Branch(pix, 0, k + 1, 250.0)
    return SkeletonGraph(nodes, branches, 5.0, degree, 1)


def test_junction_of_degree_50_is_not_enumerated():
    """51!! pairings at a junction of degree 52 ran for 13 CPU-minutes (FASTDLO 1.jpg)."""
    g = _hub(50)
    t0 = time.perf_counter()
    ok, walk, *_ = resolve(g, CentrelineSpec(), Deadline(30.0))  # the cap bounds it, not time
    assert time.perf_counter() - t0 < 1.0
    assert not ok and len(walk) >= 1


def test_combination_count_past_int64_keeps_the_cap():
    """42 crossings of 13 separate strands: 3**42 pairings wrap int64 to a negative number,
    which used to pass the `<= max_combinations` test and start an endless search."""
    m = np.zeros((700, 800), np.uint8)
    for k in range(6):
        cv2.line(m, (20, 60 + 110 * k), (780, 60 + 110 * k), 1, 7)
    for k in range(7):
        cv2.line(m, (50 + 115 * k, 20), (50 + 115 * k, 680), 1, 7)
    g = build_graph(m.astype(bool), 2.0, 3.0)
    assert sum(nd.junction for nd in g.nodes.values()) >= 40
    assert int(np.prod([3] * 42)) < 0  # the wrap that bypassed the cap
    t0 = time.perf_counter()
    valid, *_ = _resolve_once(g, CentrelineSpec(), Deadline(30.0))
    assert not valid and time.perf_counter() - t0 < 1.0


def test_large_cluttered_frame_fails_within_its_budget():
    H, W = 3000, 4000
    cam = CameraModel.preset("d435", width=W, height=H)  # straight down: the table at 0.70 m
    depth = np.full((H, W), 700, np.uint16)
    rng = np.random.default_rng(0)
    img = (200 + rng.integers(-20, 20, (H, W, 3))).astype(np.uint8)
    for _ in range(300):  # cables, tools, tape: curves of every colour and width
        pts = rng.uniform([0, 0], [W, H], (6, 2)).astype(np.int32)
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.polylines(img, [pts], False, colour, int(rng.integers(8, 40)))
    base = PerceptionProfile.load("default")
    perceiver = Perceiver(dataclasses.replace(base, budget=BudgetSpec(frame_s=0.5)))
    small = CameraModel.preset("d435")
    perceiver.perceive(img[:480, :640].copy(), depth[:480, :640].copy(), small)  # imports
    t0 = time.perf_counter()
    res = perceiver.perceive(img, depth, cam)
    elapsed = time.perf_counter() - t0
    assert elapsed < 1.0, f"{elapsed:.2f} s"
    assert res.quality.status == "fail"
    assert res.mask.shape == (H, W)  # reported in the frame's own pixels


def test_a_frame_past_its_budget_is_reported_failed_not_waited_for():
    """The deadline itself fires: with a budget shorter than any frame takes, an ordinary frame
    comes back failed with the stage it was in, no state, and nothing waits past the budget."""
    from dlo_data.ingest import perceive_frames as pf
    from dlo_data.perception.synthetic import random_rope

    cam = CameraModel.preset("d435")
    color, depth = pf.render_frame(random_rope(np.random.default_rng(4), loop=True).state, cam)
    base = PerceptionProfile.load("default")
    assert Perceiver(base).perceive(color, depth, cam).quality.status != "fail"
    tight = Perceiver(dataclasses.replace(base, budget=BudgetSpec(frame_s=1e-6)))
    t0 = time.perf_counter()
    res = tight.perceive(color, depth, cam)
    assert time.perf_counter() - t0 < 1.0
    assert res.quality.status == "fail" and "time budget 1e-06 s exceeded in" in res.quality.reason
    assert not np.isfinite(res.points).any()
