"""A bound on every perception path (issue 37, point 3).

`skeleton_graph._merge_near_junctions` rescanned every junction pair after each merge: one
cluttered 4000 x 3000 photo ran > 420 s there. The merges are now found on a grid, in the same
order: the work (distance evaluations) grows with the junctions, not with their square, and the
graphs equal the sequential rule's. Every public entry point, the photo path (segmenter +
`trace_centreline`) included, shrinks a large image first and ends within its budget.
"""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest

from dlo_data.perception import (
    CameraModel,
    Perceiver,
    PerceptionProfile,
    Tracker,
    make_segmenter,
    perceive,
    trace_centreline,
)
from dlo_data.perception import skeleton_graph as sg
from dlo_data.perception.budget import BudgetExceeded, Deadline
from dlo_data.perception.profile import BudgetSpec

cv2 = pytest.importorskip("cv2")
pytest.importorskip("skimage")


def _rescan_rule(g: sg.SkeletonGraph, max_dist: float) -> None:
    """The rule as it was written before issue 37 (every pair again after each merge)."""
    inc = sg._incidence(g)
    changed = True
    while changed:
        changed = False
        js = [n for n, nd in g.nodes.items() if nd.junction]
        for i, a in enumerate(js):
            for b in js[i + 1:]:
                if np.linalg.norm(g.nodes[a].centre - g.nodes[b].centre) < max_dist:
                    sg._merge_nodes(g, a, b, inc)
                    changed = True
                    break
            if changed:
                break


def _cloud(n: int, seed: int, spread: float) -> sg.SkeletonGraph:
    """n junctions (random centres and pixel counts) joined by straight branches to their
    successors and to free ends: clusters merge in chains, centres move as they merge."""
    rng = np.random.default_rng(seed)
    nodes, branches = {}, {}
    centres = rng.uniform(0, spread, (n, 2))
    for k in range(n):
        px = [(int(centres[k, 0]), int(centres[k, 1]))] * int(rng.integers(1, 5))
        nodes[k + 1] = sg.Node(centres[k].copy(), True, list(px))
    for k in range(n):
        j = int(rng.integers(1, n + 1))
        end = n + 1 + k
        nodes[end] = sg.Node(centres[k] + 40.0, False, [(0, 0)])
        for a, b in ((k + 1, j), (k + 1, end)):
            pix = np.linspace(nodes[a].centre, nodes[b].centre, 12)
            branches[len(branches) + 1] = sg.Branch(pix, a, b, sg._length(pix))
    return sg.SkeletonGraph(nodes, branches, 5.0, n, n)


def _same_graph(a: sg.SkeletonGraph, b: sg.SkeletonGraph) -> bool:
    if list(a.nodes) != list(b.nodes) or list(a.branches) != list(b.branches):
        return False
    for k in a.nodes:
        if not (np.array_equal(a.nodes[k].centre, b.nodes[k].centre)
                and a.nodes[k].pixels == b.nodes[k].pixels):
            return False
    return all(x.a == y.a and x.b == y.b and x.length == y.length
               and np.array_equal(x.pixels, y.pixels)
               for x, y in zip(a.branches.values(), b.branches.values()))


@pytest.mark.parametrize("seed", range(12))
def test_grid_merges_equal_the_rescan_rule(seed):
    """Same nodes (ids, order, centres to the bit), same branch ends, pixels and lengths."""
    n = [30, 80, 200][seed % 3]
    spread = [60.0, 150.0, 400.0][seed % 3]
    g = _cloud(n, seed, spread)
    ref = copy.deepcopy(g)
    _rescan_rule(ref, 6.0)
    sg._merge_near_junctions(g, 6.0)
    assert len(ref.nodes) < 2 * n  # merges did happen
    assert _same_graph(g, ref)


def test_merge_work_grows_with_the_junctions_not_their_square(monkeypatch):
    """3000 junctions in dense clusters: the rescan rule evaluated ~10^9 distances (minutes);
    the grid evaluates a few dozen per junction."""
    calls = 0
    norm = np.linalg.norm

    def counted(x, *a, **k):
        nonlocal calls
        calls += 1
        return norm(x, *a, **k)

    g = _cloud(3000, 5, 900.0)
    monkeypatch.setattr(np.linalg, "norm", counted)
    sg._merge_near_junctions(g, 6.0)
    monkeypatch.undo()
    merged = 6000 - len(g.nodes)
    assert merged > 500, merged
    assert calls < 60 * 3000, calls


def test_close_junction_contractions_equal_the_rescan_rule():
    """The heap of short branches contracts the same branches in the same order."""
    def rescan(g: sg.SkeletonGraph, max_len: float) -> None:
        inc = sg._incidence(g)
        changed = True
        while changed:
            changed = False
            for i, b in list(g.branches.items()):
                if b.a != b.b and g.nodes[b.a].junction and g.nodes[b.b].junction \
                        and b.length < max_len:
                    del g.branches[i]
                    inc[b.a].discard(i)
                    inc[b.b].discard(i)
                    sg._merge_nodes(g, b.a, b.b, inc)
                    changed = True
                    break

    for seed in range(6):
        g = _cloud(120, seed, 250.0)
        ref = copy.deepcopy(g)
        rescan(ref, 25.0)
        sg._merge_close_junctions(g, 25.0)
        assert len(ref.branches) < 240 and _same_graph(g, ref)


def _cluttered_photo(H: int = 3000, W: int = 4000, n: int = 300) -> np.ndarray:
    """Cables, tools and tape of every colour and width on a grey table."""
    rng = np.random.default_rng(0)
    img = (200 + rng.integers(-20, 20, (H, W, 3))).astype(np.uint8)
    for _ in range(n):
        pts = rng.uniform([0, 0], [W, H], (6, 2)).astype(np.int32)
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.polylines(img, [pts], False, colour, int(rng.integers(8, 40)))
    return img


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    return _cluttered_photo()


SLACK_S = 0.5  # the last stage before a deadline check, and a loaded 2-core machine


@pytest.mark.parametrize("profile", ["default", "mbest_pink"])
def test_photo_path_ends_within_its_budget(photo, profile):
    """segment + trace_centreline with their defaults, as tests/test_perception_real.py calls
    them: the image is segmented at the working size (the mask comes back at full size) and
    the trace ends within the default budget, failed (clutter is not one rope)."""
    prof = PerceptionProfile.load(profile)
    seg = make_segmenter(prof)
    trace_centreline(seg.segment(photo[:480, :640].copy()).mask)  # imports
    t0 = time.perf_counter()
    s = seg.segment(photo)
    t_seg = time.perf_counter() - t0
    line = trace_centreline(s.mask, prof.centreline)
    t_all = time.perf_counter() - t0
    assert s.mask.shape == photo.shape[:2] and s.info["working_scale"] == pytest.approx(0.32)
    assert t_seg < 1.0, f"segmentation {t_seg:.2f} s"  # issue 37: 4 of 10 photos took > 1 s
    assert t_all < BudgetSpec().frame_s + t_seg + SLACK_S, f"{t_all:.2f} s"
    assert not line.ok


def test_a_trace_past_its_own_budget_comes_back_failed(photo):
    """Without a deadline the call owns one and reports running past it; with the caller's
    deadline it raises for the caller (the Perceiver) to report."""
    mask = make_segmenter(PerceptionProfile.load("default")).segment(photo).mask
    t0 = time.perf_counter()
    with pytest.raises(BudgetExceeded):
        trace_centreline(mask, deadline=Deadline(0.01))
    assert time.perf_counter() - t0 < 0.01 + SLACK_S
    line = trace_centreline(mask, deadline=0.01)  # seconds: the call's own deadline
    assert not line.ok and "time budget 0.01 s exceeded in" in line.reason


def test_small_images_are_segmented_as_before():
    """At or below the working size nothing is scaled: the Perceiver's frames, mBEST's photos."""
    prof = PerceptionProfile.load("default")
    seg = make_segmenter(prof)
    img = _cluttered_photo(480, 640, 8)
    a = seg.segment(img)
    b = seg._segment(img)
    assert "working_scale" not in a.info and np.array_equal(a.mask, b.mask) and a.box == b.box


def test_rgbd_entry_points_end_within_their_budget(photo):
    """perceive(), Perceiver.perceive and Tracker.perceive on the same photo with depth."""
    H, W = photo.shape[:2]
    cam = CameraModel.preset("d435", width=W, height=H)
    depth = np.full((H, W), 700, np.uint16)
    perceiver = Perceiver("default")
    small = CameraModel.preset("d435")
    perceiver.perceive(photo[:480, :640].copy(), depth[:480, :640].copy(), small)  # imports
    budget = perceiver.profile.budget.frame_s
    for call in (lambda: perceiver.perceive(photo, depth, cam),
                 lambda: perceive(photo, depth, cam),
                 lambda: Tracker(perceiver).perceive(photo, depth, cam)):
        t0 = time.perf_counter()
        res = call()
        elapsed = time.perf_counter() - t0
        assert elapsed < budget + SLACK_S, f"{elapsed:.2f} s"
        assert res.quality.status == "fail" and res.mask.shape == (H, W)
