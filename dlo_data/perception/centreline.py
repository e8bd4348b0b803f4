"""Ordered centreline of a rope mask: skeleton graph -> crossing resolution -> one chain.

At every junction the branches are paired by direction continuity (least bending). A global rule
comes first (docs/findings.md, 'Crossing resolution'): among the pairings of all junctions, only
those that make one open chain covering every branch are acceptable, and of those the least total
bending wins (the per-junction optimum is tried first: when it is already one chain it is the
global optimum).
The chain's ends are then extended along their tangents to the mask's end caps, and the pixel
path is smoothed for sub-pixel accuracy.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from dlo_data.perception.budget import UNBOUNDED, Deadline
from dlo_data.perception.numeric import row_norms, segment_lengths
from dlo_data.perception.profile import CentrelineSpec
from dlo_data.perception.skeleton_graph import SkeletonGraph, build_graph

_UNPAIRED_COST = np.pi / 2  # a chain end at a junction (a rope end touching a strand)


@dataclass
class Centreline:
    """Ordered (u, v) pixel path of the rope plus how the traversal went."""

    points: np.ndarray  # (M, 2) float64 (u, v), ~1 px apart, smoothed
    ok: bool  # one open chain through every branch of the skeleton
    n_endpoints: int  # free ends of the pruned skeleton
    n_junctions: int  # junction nodes of the pruned skeleton
    n_crossings: int  # junctions the chain passes twice
    crossings_resolved: int
    coverage: float  # share of skeleton branch length the chain walks
    width_px: float
    node_of_point: np.ndarray  # (M,) int: junction node a point bridges, -1 elsewhere
    reason: str = ""
    n_ropes: int = 1  # open strands of rope length found; 2+ means several ropes, not one
    prior_decided: int = 0  # 1 when the previous frame's state chose the crossing pairing
    ends_at_junction: int = 0  # chain ends on a junction (a rope end at a crossing: a T)


    @property
    def length_px(self) -> float:
        return float(segment_lengths(self.points).sum())


def _direction(g: SkeletonGraph, half: tuple[int, int], reach: float) -> np.ndarray:
    """Unit direction of a branch leaving its node, averaged over `reach` pixels."""
    i, side = half
    p = g.branches[i].pixels
    if side == 1:
        p = p[::-1]
    seg = segment_lengths(p)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k0 = int(np.searchsorted(cum, min(0.5 * reach, cum[-1] * 0.3)))
    k1 = int(np.searchsorted(cum, min(1.5 * reach, cum[-1])))
    k1 = min(max(k1, k0 + 1), len(p) - 1)
    k0 = min(k0, k1 - 1) if k1 > 0 else 0
    d = p[k1] - p[k0] if k1 > k0 else p[-1] - p[0]
    n = math.sqrt(d.dot(d))  # np.linalg.norm(d)'s arithmetic, without its overhead
    return d / n if n > 0 else np.zeros(2)


def _bend(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) between direction a reversed and direction b: arccos of -a.b clipped to
    [-1, 1] (by min/max: np.clip's value, a tenth of its overhead on a scalar; NaN stays NaN)."""
    return float(np.arccos(min(max(-a @ b, -1.0), 1.0)))


def _matchings(halves: list, allow_unpaired: int) -> list[tuple[list, list]]:
    """All ways to pair up `halves`, leaving exactly `allow_unpaired` of them unpaired."""
    if not halves:
        return [([], [])] if allow_unpaired == 0 else []
    if len(halves) < allow_unpaired:
        return []
    out = []
    first, rest = halves[0], halves[1:]
    if allow_unpaired > 0:
        for pairs, single in _matchings(rest, allow_unpaired - 1):
            out.append((pairs, [first] + single))
    for k in range(len(rest)):
        other = rest[k]
        for pairs, single in _matchings(rest[:k] + rest[k + 1:], allow_unpaired):
            out.append(([(first, other)] + pairs, single))
    return out


def _greedy_matching(halves: list, dirs: dict) -> tuple[list, list]:
    """Least-bending pairs first: the one pairing offered at a junction too big to enumerate."""
    cand = sorted((_bend(dirs[a], dirs[b]), a, b)
                  for k, a in enumerate(halves) for b in halves[k + 1:])
    used: set = set()
    pairs = []
    for _, a, b in cand:
        if a not in used and b not in used:
            pairs.append((a, b))
            used |= {a, b}
    return pairs, [h for h in halves if h not in used]


def _half_level(g: SkeletonGraph, half: tuple[int, int]) -> float:
    """Median measured height (rope radii) along a branch 0.9-2.5 rope widths from its node
    (NaN without depth): outside the junction, where the lower strand is no longer hidden."""
    if g.height is None:
        return float("nan")
    i, side = half
    b = g.branches[i]
    w = max(g.width_px, 2.0)
    if b.a != b.b and g.nodes[b.a].junction and g.nodes[b.b].junction \
            and b.length < SHARED_WIDTHS * w:
        return float("nan")  # a stretch both strands share (two Y's of a shallow crossing)
    p = b.pixels
    p = p[::-1] if side == 1 else p
    p = p[:int(2.5 * w) + 3]  # pixels are >= 1 px apart: 2.5 widths of arc lie in these
    cum = np.concatenate([[0.0], np.cumsum(segment_lengths(p))]) if len(p) > 1 else np.zeros(1)
    sel = p[(cum >= 0.9 * w) & (cum <= 2.5 * w)]
    if len(sel) < 3:
        return float("nan")
    H, W = g.height.shape
    r = np.clip(np.round(sel[:, 0]).astype(int), 0, H - 1)
    c = np.clip(np.round(sel[:, 1]).astype(int), 0, W - 1)
    h = g.height[r, c]
    h = h[np.isfinite(h)]
    return float(np.median(h)) if len(h) >= 3 else float("nan")


SHARED_WIDTHS = 6.0  # a junction-to-junction branch shorter than this may hold both strands
DEPTH_WEIGHT = 0.6  # radians of bending one rope radius of level change through a pair is worth
DEPTH_TOL = 0.4  # radii of level difference within a strand that depth noise explains
DEPTH_CAP = 3.0  # radii: a level step counts at most this much (a lifted stretch, a bad pixel)


def _level_cost(la: float, lb: float) -> float:
    """Bending-equivalent cost of pairing two halves whose levels are la, lb (radii): a strand
    keeps its level through a crossing (the upper one is raised a diameter on both sides)."""
    if not (math.isfinite(la) and math.isfinite(lb)):
        return 0.0
    return DEPTH_WEIGHT * min(max(abs(la - lb) - DEPTH_TOL, 0.0), DEPTH_CAP)


def _node_options(g: SkeletonGraph, n: int, reach: float, max_degree: int,
                  halves: list[tuple[int, int]] | None = None
                  ) -> list[tuple[float, list, list]]:
    """Pairings of a junction's branches, least cost first (`halves`: `g.incident(n)` where
    the caller has it from `SkeletonGraph.halves_by_node`). A pair's cost is its bending plus,
    where depth is known (`SkeletonGraph.height`), the level change it would make a strand go
    through (`_level_cost`): continuity of direction and of height on both strands.

    A rope crossing has degree 4 (6 where three strands meet); a junction above `max_degree` is
    clutter, whose pairings (51!! at degree 52) cannot be enumerated: it gets the greedy one only.
    """
    halves = g.incident(n) if halves is None else halves
    dirs = {h: _direction(g, h, reach) for h in halves}
    levels = ({h: _half_level(g, h) for h in halves} if g.height is not None
              and len(halves) <= max_degree else None)
    opts = []
    matchings = (_matchings(halves, len(halves) % 2) if len(halves) <= max_degree
                 else [_greedy_matching(halves, dirs)])
    for pairs, single in matchings:
        cost = sum(_bend(dirs[a], dirs[b]) for a, b in pairs)
        if levels is not None:
            cost += sum(_level_cost(levels[a], levels[b]) for a, b in pairs)
        opts.append((cost + _UNPAIRED_COST * len(single), pairs, single))
    opts.sort(key=lambda o: o[0])
    return opts


def _chains(g: SkeletonGraph, pairing: dict) -> list[tuple[bool, list[tuple[int, int]]]]:
    """Walk the branches joined by `pairing` (half -> half); returns (open, [(branch, dir)])."""
    seen: set[int] = set()
    out = []
    starts = [(i, 0) for i in g.branches if (i, 0) not in pairing] + \
             [(i, 1) for i in g.branches if (i, 1) not in pairing]
    for is_start in (True, False):
        pool = starts if is_start else [(i, 0) for i in g.branches]
        for h in pool:
            if h[0] in seen:
                continue
            walk = []
            cur = h
            closed = False
            while True:
                i, side = cur
                if i in seen:
                    closed = True
                    break
                seen.add(i)
                walk.append((i, side))  # side = the half we enter by
                exit_half = (i, 1 - side)
                nxt = pairing.get(exit_half)
                if nxt is None:
                    break
                cur = nxt
            out.append((not closed and is_start, walk))
    return out


def _evaluate(g: SkeletonGraph, choice: list[tuple[float, list, list]]):
    pairing: dict = {}
    for _, pairs, _single in choice:
        for a, b in pairs:
            pairing[a] = b
            pairing[b] = a
    chains = _chains(g, pairing)
    valid = len(chains) == 1 and chains[0][0] and len(chains[0][1]) == len(g.branches)
    return valid, chains


def _chain_length(g: SkeletonGraph, walk: list[tuple[int, int]]) -> float:
    return sum(g.branches[i].length for i, _ in walk)


def _through_cost(g: SkeletonGraph, walk: list[tuple[int, int]], shared: frozenset,
                  reach: float) -> float:
    """Bending of each strand across a shared stretch, from the branch before to the one after.

    Two strands crossing at a shallow angle share a stretch of skeleton between two Y junctions;
    at each Y alone both continuations bend alike (a tie), but a strand goes on straight across
    the whole stretch: entering from the upper left, it leaves to the lower right.
    """
    cost = 0.0
    for k in range(1, len(walk) - 1):
        if walk[k][0] not in shared:
            continue
        (ip, sp), (i_next, s_next) = walk[k - 1], walk[k + 1]
        back = _direction(g, (ip, 1 - sp), reach)  # along the branch before, away from it
        ahead = _direction(g, (i_next, s_next), reach)  # along the branch after
        cost += _bend(back, ahead)
    return cost


def _resolve_once(g: SkeletonGraph, spec: CentrelineSpec, deadline: Deadline = UNBOUNDED,
                  shared: frozenset = frozenset()):
    junctions = [n for n, nd in g.nodes.items() if nd.junction]
    reach = max(1.5 * g.width_px, 6.0)
    options = []
    by_node = g.halves_by_node()
    for n in junctions:
        options.append(_node_options(g, n, reach, spec.max_junction_degree,
                                     by_node.get(n, [])))
        deadline.check("crossing resolution")
    best = [o[0] for o in options]
    valid, chains = _evaluate(g, best)
    best_cost = sum(c[0] for c in best)
    if not valid or shared:  # with a shared stretch the per-junction optimum may be a tie
        sizes = [len(o) for o in options]
        total = math.prod(sizes)  # Python ints: np.prod wrapped past int64 and skipped the cap
        best_cost = np.inf
        if total <= spec.max_combinations:
            for k, combo in enumerate(itertools.product(*options)):
                if k % 64 == 0:
                    deadline.check("crossing resolution")
                cost = sum(c[0] for c in combo)
                if cost >= best_cost:
                    continue
                ok, ch = _evaluate(g, list(combo))
                if ok and shared:
                    cost += _through_cost(g, ch[0][1], shared, 2 * reach)
                if ok and cost < best_cost:
                    best_cost, best, valid, chains = cost, list(combo), True, ch
    return valid, best, chains, best_cost, options


def resolve(g: SkeletonGraph, spec: CentrelineSpec, deadline: Deadline = UNBOUNDED,
            prior_rc: np.ndarray | None = None
            ) -> tuple[bool, list[tuple[int, int]], int, int]:
    """Pick junction pairings; returns (one chain?, the walk, crossings passed twice, 1 if the
    prior decided the pairing else 0).

    When no pairing gives one chain, a branch joining two odd junctions may be one that two
    strands share (a shallow crossing, or strands lying side by side): it is then walked twice.
    `prior_rc` (the previous frame's state in this image's (row, col) pixels) settles pairings
    that bend alike (`_agree_with_prior`).
    """
    valid, best, chains, _, options = _resolve_once(g, spec, deadline)
    shared_pair: frozenset = frozenset()
    if not valid:
        by_node = g.halves_by_node()
        odd = {n for n, nd in g.nodes.items() if nd.junction and len(by_node.get(n, ())) % 2}
        shared = sorted((b.length, i) for i, b in g.branches.items()
                        if b.a != b.b and b.a in odd and b.b in odd)
        for _, i in shared[:6]:  # shortest first: the likeliest shared stretch
            b = g.branches[i]
            dup = max(g.branches) + 1
            g.branches[dup] = type(b)(b.pixels, b.a, b.b, b.length)
            ok, choice, ch, _, opts = _resolve_once(g, spec, deadline, frozenset((i, dup)))
            if ok:
                valid, best, chains, options = True, choice, ch, opts
                shared_pair = frozenset((i, dup))
                break
            del g.branches[dup]
    if not valid:  # fall back to the longest open chain of the least-bending pairing
        _, chains = _evaluate(g, [o[0] for o in options])
        open_chains = [c for c in chains if c[0]] or chains
        walk = max(open_chains, key=lambda c: _chain_length(g, c[1]))[1]
        return False, walk, 0, 0
    crossings = sum(1 for c in best if len(c[1]) >= 2)
    walk = chains[0][1]
    if prior_rc is not None and options and _prior_applies(g, prior_rc):
        alt = _agree_with_prior(g, spec, options, walk, prior_rc, deadline, shared_pair)
        if alt is not None:
            return True, alt[0], alt[1], 1
    return True, walk, crossings, 0


PRIOR_WEIGHT = 0.2  # radians of bending one rope width of disagreement with the prior is worth
_PRIOR_POINTS = 64


def _polyline_at(p: np.ndarray, k: int) -> np.ndarray:
    """k points at equal arc length along a polyline (M, 2)."""
    seg = segment_lengths(p)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if len(p) < 2 or cum[-1] <= 0:
        return np.repeat(p[:1], k, axis=0)
    s = np.linspace(0.0, cum[-1], k)
    return np.column_stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])])


def prior_distance_px(path_rc: np.ndarray, prior_rc: np.ndarray) -> float:
    """Mean distance (px) between a pixel path and the prior, point by point at equal arc
    length, under the better of the two end orders: the order matters, not just the pixels
    (a loop walked the wrong way round covers the same pixels but disagrees point by point)."""
    a, b = _polyline_at(path_rc, _PRIOR_POINTS), _polyline_at(prior_rc, _PRIOR_POINTS)
    return float(min(row_norms(a - b).mean(),
                     row_norms(a[::-1] - b).mean()))


def _prior_applies(g: SkeletonGraph, prior_rc: np.ndarray) -> bool:
    """The prior describes this piece only when the piece is about the whole rope (a piece cut
    off by an occluder would be compared with the whole rope's arc length)."""
    seen = sum(b.length for b in g.branches.values())
    expected = float(segment_lengths(prior_rc).sum())
    return expected > 0 and 0.75 <= seen / expected <= 1.33


def _agree_with_prior(g: SkeletonGraph, spec: CentrelineSpec, options: list, walk: list,
                      prior_rc: np.ndarray, deadline: Deadline, shared: frozenset = frozenset()
                      ) -> tuple[list[tuple[int, int]], int] | None:
    """The valid pairing of least bending + PRIOR_WEIGHT x (disagreement with the previous
    frame, in rope widths), if it is not the one geometry alone chose; else None.

    Geometry decides a crossing whose pairings bend very differently (a rope goes straight
    across); where they bend alike (shallow crossings, blobs that blur the branch directions)
    the previous frame's state, projected into this image, decides: a rope at rest between two
    frames keeps its crossings (issue 22, tracking across frames)."""
    if math.prod(len(o) for o in options) > spec.max_combinations:
        return None
    width = max(g.width_px, 1.0)
    pts, _ = _walk_points(g, walk)
    chosen_cost = None
    best: tuple[float, list, int] | None = None
    for k, combo in enumerate(itertools.product(*options)):
        if k % 64 == 0:
            deadline.check("crossing resolution (prior)")
        ok, ch = _evaluate(g, list(combo))
        if not ok:
            continue
        w = ch[0][1]
        bend = sum(c[0] for c in combo)
        if shared:
            bend += _through_cost(g, w, shared, 2 * max(1.5 * g.width_px, 6.0))
        p, _ = _walk_points(g, w)
        total = bend + PRIOR_WEIGHT * prior_distance_px(p, prior_rc) / width
        if len(p) == len(pts) and np.array_equal(p, pts):
            chosen_cost = total
        if best is None or total < best[0]:
            best = (total, w, sum(1 for c in combo if len(c[1]) >= 2))
    if best is None or chosen_cost is None or best[0] >= chosen_cost - 1e-9:
        return None
    return best[1], best[2]


MIN_ROPE_WIDTHS = 15.0  # an open strand shorter than this many widths is a spur, not a rope


def _count_ropes(g: SkeletonGraph, spec: CentrelineSpec, deadline: Deadline = UNBOUNDED) -> int:
    """Open chains of the least-bending pairing that are long enough to be ropes.

    With every junction's branches paired, an open chain ends at two free ends: one rope gives
    one chain, two cables crossing each other give two (their four ends), however they cross.
    """
    reach = max(1.5 * g.width_px, 6.0)
    choice = []
    by_node = g.halves_by_node()
    for n, nd in g.nodes.items():
        if nd.junction:
            choice.append(_node_options(g, n, reach, spec.max_junction_degree,
                                        by_node.get(n, []))[0])
            deadline.check("counting ropes")
    _, chains = _evaluate(g, choice)
    long = [c for c in chains if c[0] and _chain_length(g, c[1]) >= MIN_ROPE_WIDTHS * g.width_px]
    return max(len(long), 1)


def _walk_points(g: SkeletonGraph, walk: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate the oriented branches; points inside junctions are tagged with the node."""
    pts, tags = [], []
    for i, side in walk:
        b = g.branches[i]
        p = b.pixels if side == 0 else b.pixels[::-1]
        start_node, end_node = (b.a, b.b) if side == 0 else (b.b, b.a)
        tag = np.full(len(p), -1)
        for node, sl in ((start_node, slice(0, None)), (end_node, slice(None, None, -1))):
            if g.nodes[node].junction:
                c = g.nodes[node].centre
                near = row_norms(p - c) < 0.75 * g.width_px
                # only the run of points next to that end
                run = np.cumprod(near[sl]).astype(bool)
                tag[sl][run] = node
        if pts:
            p, tag = p[1:], tag[1:]  # the shared node centre
        pts.append(p)
        tags.append(tag)
    return np.concatenate(pts), np.concatenate(tags)


PASSAGE_CUT = 0.0  # rope widths beyond a junction's pixels redrawn too (1.0 was measured
# worse: 42.3 / 48.9 % of crossing frames stored on seeds 0 / 2 instead of 51.4 / 58.7 %)


def _redraw_passages(g: SkeletonGraph, pts: np.ndarray, tags: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Each passage of the chain through a junction redrawn as a cubic Hermite curve from where
    the incoming branch leaves the junction's pixels (+ PASSAGE_CUT widths) to where the
    outgoing one does, along both branches' tangents, instead of through the junction's centre:
    a merged junction's centre lies off both strands, and a path pulled through it lies off the
    rope over a few points (issue 37, kind 1). The chain's ends are left as they are.

    Measured with the depth pairing and checks (crossing frames stored within 20 mm, seeds
    0 / 2 / 5): 50.3 / 52.2 / 54.7 % -> 51.4 / 58.7 / 54.7 %, still none stored > 20 mm off;
    an earlier version without those checks (session 11) let two wrong frames through."""
    w = max(g.width_px, 2.0)
    out_p, out_t = [], []
    k0 = 0
    n = len(pts)
    idx = np.flatnonzero(tags >= 0)
    if not len(idx):
        return pts, tags
    cuts = np.flatnonzero(np.diff(idx) > 1)
    runs = list(zip(np.concatenate([[idx[0]], idx[cuts + 1]]),
                    np.concatenate([idx[cuts], [idx[-1]]])))
    for a, b in runs:
        if a <= 0 or b >= n - 1:
            continue
        node = int(tags[a])
        nd = g.nodes.get(node)
        if nd is None:
            continue
        px = np.asarray(nd.pixels, np.float64)
        reach = PASSAGE_CUT * w + (float(row_norms(px - nd.centre).max()) if len(px) else 0.0)
        # points ~1 px apart: none farther along the chain than `reach` + 2 px can be nearer
        span = int(reach) + 3
        w0, w1 = max(a - span, 0), min(b + span + 1, n)
        d = np.full(n, np.inf)
        d[w0:w1] = row_norms(pts[w0:w1] - nd.centre)
        lo, hi = a, b
        while lo > k0 + 1 and d[lo - 1] < reach:
            lo -= 1
        while hi < n - 2 and d[hi + 1] < reach:
            hi += 1
        lo, hi = lo - 1, hi + 1  # the last own points on either side
        if lo <= k0 or hi >= n - 1:
            continue
        k = max(int(round(w)), 2)
        t_in = pts[lo] - pts[max(lo - k, 0)]
        t_out = pts[min(hi + k, n - 1)] - pts[hi]
        gap = float(np.hypot(*(pts[hi] - pts[lo])))
        if gap < 1.0 or not (np.any(t_in) and np.any(t_out)):
            continue
        t_in = t_in / float(np.hypot(*t_in)) * gap
        t_out = t_out / float(np.hypot(*t_out)) * gap
        m = max(int(np.ceil(gap)), 2)
        u = np.linspace(0.0, 1.0, m + 1)[1:-1, None]
        h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
        h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
        curve = h00 * pts[lo] + h10 * t_in + h01 * pts[hi] + h11 * t_out
        out_p += [pts[k0:lo + 1], curve]
        out_t += [tags[k0:lo + 1], np.full(len(curve), node)]
        k0 = hi
    if k0 == 0:
        return pts, tags
    out_p.append(pts[k0:])
    out_t.append(tags[k0:])
    return np.concatenate(out_p), np.concatenate(out_t)


def _resample_uniform(p: np.ndarray, step: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    seg = segment_lengths(p)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return p[:1], np.zeros(1)
    s = np.linspace(0, cum[-1], max(int(np.ceil(cum[-1] / step)) + 1, 2))
    return np.column_stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])]), np.interp(
        s, cum, np.arange(len(p)))


def _smooth(p: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along the path; odd reflection at the ends keeps them in place."""
    if sigma <= 0 or len(p) < 5:
        return p
    from scipy.ndimage import gaussian_filter1d

    pad = min(int(3 * sigma) + 1, len(p) - 1)
    head = 2 * p[0] - p[pad:0:-1]
    tail = 2 * p[-1] - p[-2:-pad - 2:-1]
    q = gaussian_filter1d(np.concatenate([head, p, tail]), sigma, axis=0, mode="nearest")
    return q[pad:pad + len(p)]


def _extend_end(p: np.ndarray, mask: np.ndarray, half_width: float, reach: float,
                widths: float = 2.0) -> np.ndarray:
    """Points to add before p[0] so the chain ends at the cap centre of the mask's end
    (marching at most `widths` rope widths along the end's tangent)."""
    H, W = mask.shape
    seg = segment_lengths(p)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = min(int(np.searchsorted(cum, reach)), len(p) - 1)
    if k == 0:
        return p[:0]
    t = p[0] - p[k]
    t /= math.sqrt(t.dot(t))
    e = 0.0
    border = False
    # the march in Python floats: the same IEEE operations as on the 2-vectors, a fraction of
    # their overhead (up to 4 widths / 0.5 px steps a chain end)
    (p0, p1), (t0, t1) = p[0].tolist(), t.tolist()
    while e < 2 * widths * half_width + 2:
        s = e + 0.5
        r, c = int(round(p0 + s * t0)), int(round(p1 + s * t1))
        if not (0 <= r < H and 0 <= c < W):
            border = True
            break
        if not mask[r, c]:
            break
        e += 0.5
    ext = e if border else e - half_width
    if ext <= 0.5:
        return p[:0]
    n = int(np.ceil(ext))
    return p[0] + t * np.linspace(ext, ext / n, n)[:, None]


JUNCTION_END_WIDTHS = 4.0


def _end_reach(g: SkeletonGraph, node: int) -> float:
    """How far (rope widths) a chain end at `node` may be extended to the mask's end cap.

    A free end: 2 widths (the skeleton stops about a half width short of the cap). A chain
    that ends at a junction (an unpaired branch): a rope end lying along or across another
    strand just past a crossing leaves no skeleton branch of its own (the two strands share
    the skeleton there), and without the march the end was cut 1-3 widths short (issue 37:
    the commonest "length 2-4 % short with a crossing"); across a strand at a T the march
    leaves the mask within a half width and adds nothing."""
    return JUNCTION_END_WIDTHS if g.nodes[node].junction else 2.0


MAX_BRIDGE_ANGLE = np.radians(60)  # an occluded stretch leaves and enters about straight
BRIDGED = -2  # node_of_point tag of points bridging a gap between mask pieces (occluded)


def trace_centreline(mask: np.ndarray, spec: CentrelineSpec | None = None,
                     deadline: Deadline | float | None = None,
                     working_size_px: int | None = None,
                     prior_uv: np.ndarray | None = None,
                     box: tuple[int, int, int, int] | None = None,
                     pieces: int | None = None,
                     height: np.ndarray | None = None) -> Centreline:
    """Ordered centreline (u, v) of the rope in a boolean mask; see `_trace`.

    `height` (the mask's shape): measured surface height above the table in rope radii, NaN
    where unknown (`crossings.surface_radii`); with it a crossing's pairing keeps each strand
    at its level (the upper strand one diameter higher on both sides).

    Every call is bounded (issue 37): `deadline` None or a number of seconds gives the call
    its own deadline (None: the default `BudgetSpec.frame_s`), and past it a failed Centreline
    comes back whose reason says "time budget ... exceeded in <stage>"; a caller's `Deadline`
    raises BudgetExceeded instead, for the caller to report (`Deadline(0)`: unbounded).
    `working_size_px` None is the default `BudgetSpec.working_size_px` (0: never downscale)."""
    from dlo_data.perception.budget import BudgetExceeded
    from dlo_data.perception.profile import BudgetSpec

    if working_size_px is None:
        working_size_px = BudgetSpec().working_size_px
    if not isinstance(deadline, Deadline):
        # a process's first trace imports scikit-image and SciPy (~1 s on a loaded 2-core
        # machine): that is start-up, not this mask's work, and must not eat its budget
        from dlo_data.perception._deps import load_classical

        load_classical()
    if isinstance(deadline, Deadline):
        return _trace(mask, spec, deadline, working_size_px, prior_uv, box, pieces, height)
    budget_s = BudgetSpec().frame_s if deadline is None else float(deadline)
    try:
        return _trace(mask, spec, Deadline(budget_s), working_size_px, prior_uv, box, pieces,
                      height)
    except BudgetExceeded as e:
        return Centreline(np.zeros((0, 2)), False, 0, 0, 0, 0, 0.0, 0.0, np.zeros(0, int),
                          str(e))


def _trace(mask: np.ndarray, spec: CentrelineSpec | None, deadline: Deadline,
           working_size_px: int, prior_uv: np.ndarray | None,
           box: tuple[int, int, int, int] | None, pieces: int | None,
           height: np.ndarray | None = None) -> Centreline:
    """Ordered centreline (u, v) of the rope in a boolean mask; see the module docstring.

    A mask in several pieces (the rope cut by an occluder) gives one chain per piece; the chains
    are then joined end to end in the order and orientation of least gap + bending, bridged by
    a curve that leaves and enters along the ends' tangents (points tagged BRIDGED).
    `deadline` bounds the work (BudgetExceeded past it); a mask whose long side exceeds
    `working_size_px` (> 0) is traced downscaled and its points scaled back. `prior_uv` (M, 2):
    the previous frame's state projected into this image (tracking); it settles crossings whose
    pairings bend alike, in a mask of one piece. `box` (x, y, w, h: the mask's bounding box)
    and `pieces` (its 8-connected pieces), where the segmenter knows them, spare scans of the
    mask (`Segmentation.box`, `.pieces`).
    """
    spec = spec or CentrelineSpec()
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    from dlo_data.perception.budget import working_scale

    scale = working_scale(*mask.shape[:2], working_size_px)
    if height is not None and height.shape != mask.shape[:2]:
        height = None
    if scale < 1.0:
        h0, w0 = mask.shape[:2]
        size = (max(int(round(w0 * scale)), 1), max(int(round(h0 * scale)), 1))
        small = cv2.resize(mask.astype(np.uint8) * 255, size, interpolation=cv2.INTER_AREA) > 127
        sx0, sy0 = size[0] / mask.shape[1], size[1] / mask.shape[0]
        small_prior = None if prior_uv is None else \
            (np.asarray(prior_uv, np.float64) + 0.5) * np.array([sx0, sy0]) - 0.5
        line = _trace(small, spec, deadline, 0, small_prior, None, None)
        sx, sy = mask.shape[1] / size[0], mask.shape[0] / size[1]
        line.points = (line.points + 0.5) * np.array([sx, sy]) - 0.5
        line.width_px *= 0.5 * (sx + sy)
        return line
    m8 = mask.view(np.uint8) if mask.dtype == np.bool_ and mask.flags.c_contiguous else \
        np.ascontiguousarray(mask, dtype=np.uint8)
    x, y, w, h = box if box is not None else cv2.boundingRect(m8)
    if w == 0 or h == 0:
        return _trace_piece(mask, spec)
    from dlo_data.perception.segment import connected_components, count_components

    m8 = m8[y:y + h, x:x + w]
    if pieces is None:
        pieces = count_components(m8, 8)
    if pieces <= 1:  # one piece, the usual case: no stats needed
        return _trace_piece(mask, spec, deadline, prior_uv, (x, y, w, h), height)
    n, labels, stats, _ = connected_components(m8, 8)
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA])[:5] + 1
    parts = []
    for i in order:
        piece = np.zeros(mask.shape, bool)
        piece[y:y + h, x:x + w] = labels == i
        parts.append(_trace_piece(piece, spec, deadline, height=height))
    parts = [p for p in parts if len(p.points) >= 2]
    if len(parts) <= 1:
        return parts[0] if parts else _trace_piece(mask, spec, deadline)
    return _join(parts, spec, deadline)


def _tangent(p: np.ndarray, reach: float) -> np.ndarray:
    """Unit direction leaving the path at p[-1] (its last `reach` pixels)."""
    seg = segment_lengths(p[::-1])
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = min(int(np.searchsorted(cum, reach)), len(p) - 1)
    d = p[-1] - p[-1 - k] if k > 0 else np.array([1.0, 0.0])
    return d / max(float(np.linalg.norm(d)), 1e-9)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arccos(np.clip(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-9),
                                   -1, 1)))


def _join(parts: list[Centreline], spec: CentrelineSpec, deadline: Deadline = UNBOUNDED
          ) -> Centreline:
    width = float(np.median([p.width_px for p in parts]))
    reach = max(2.0 * width, 6.0)
    max_gap = spec.max_gap_factor * width
    best: tuple[float, list] | None = None
    for perm in itertools.permutations(range(len(parts))):
        if perm[0] > perm[-1]:
            continue  # the reversed order is the same chain
        deadline.check("joining mask pieces")
        for flips in itertools.product((False, True), repeat=len(parts)):
            paths = [parts[i].points[::-1] if f else parts[i].points for i, f in zip(perm, flips)]
            cost = 0.0
            for a, b in zip(paths, paths[1:]):
                gap = b[0] - a[-1]
                g = float(np.linalg.norm(gap))
                if g > max_gap:
                    cost = np.inf
                    break
                t_out, t_in = _tangent(a, reach), -_tangent(b[::-1], reach)
                bend = _angle(t_out, gap) + _angle(gap, t_in) if g > 1 else _angle(t_out, t_in)
                if g > 2 * width and max(_angle(t_out, gap), _angle(gap, t_in)) > MAX_BRIDGE_ANGLE:
                    cost = np.inf  # the ends do not point at each other: two ropes, not one cut
                    break
                cost += g / width + 3.0 * bend
            if best is None or cost < best[0]:
                best = (cost, [(perm, flips, paths)])
    if best is None or not np.isfinite(best[0]):
        longest = max(parts, key=lambda p: p.length_px)
        total = sum(p.length_px for p in parts)
        longest.coverage *= longest.length_px / total
        longest.ok = False
        n_ropes = sum(p.n_ropes for p in parts if p.length_px >= MIN_ROPE_WIDTHS * width)
        longest.n_ropes = max(n_ropes, 1)
        longest.reason = (f"{n_ropes} ropes, not one" if n_ropes > 1
                          else f"{len(parts)} mask pieces too far apart to join")
        return longest
    perm, flips, paths = best[1][0]
    pts, tags = [], []
    offset = 0  # node ids are per piece: shift them so two pieces' nodes never share an id
    for k, (i, f) in enumerate(zip(perm, flips)):
        part = parts[i]
        pts.append(paths[k])
        tag = part.node_of_point[::-1] if f else part.node_of_point
        tags.append(np.where(tag >= 0, tag + offset, tag))
        offset += int(part.node_of_point.max(initial=-1)) + 1
        if k + 1 < len(paths):
            a, b = paths[k], paths[k + 1]
            g = float(np.linalg.norm(b[0] - a[-1]))
            m = max(int(np.ceil(g)), 2)
            s = np.linspace(0, 1, m + 1)[1:-1, None]
            t0, t1 = _tangent(a, reach) * g, -_tangent(b[::-1], reach) * g
            h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
            h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
            pts.append(h00 * a[-1] + h10 * t0 + h01 * b[0] + h11 * t1)
            tags.append(np.full(len(s), BRIDGED))
    lengths = np.array([p.length_px for p in parts])
    return Centreline(
        points=np.concatenate(pts), ok=all(p.ok for p in parts),
        n_endpoints=sum(p.n_endpoints for p in parts),
        n_junctions=sum(p.n_junctions for p in parts),
        n_crossings=sum(p.n_crossings for p in parts),
        crossings_resolved=sum(p.crossings_resolved for p in parts),
        coverage=float(np.average([p.coverage for p in parts], weights=lengths)),
        width_px=width, node_of_point=np.concatenate(tags),
        reason="; ".join(p.reason for p in parts if p.reason)
        or f"{len(parts)} pieces joined across {len(parts) - 1} gap(s)",
        n_ropes=max(p.n_ropes for p in parts),
        ends_at_junction=sum(p.ends_at_junction for p in parts),
    )


def _trace_piece(mask: np.ndarray, spec: CentrelineSpec, deadline: Deadline = UNBOUNDED,
                 prior_uv: np.ndarray | None = None,
                 box: tuple[int, int, int, int] | None = None,
                 height: np.ndarray | None = None) -> Centreline:
    empty = np.zeros((0, 2))
    from dlo_data.perception._deps import require

    bx, by, bw, bh = box if box is not None else \
        require("cv2", "opencv-python-headless").boundingRect(mask.astype(np.uint8))
    if bw == 0 or bh == 0:
        return Centreline(empty, False, 0, 0, 0, 0, 0.0, 0.0, np.zeros(0, int), "empty mask")
    r0, r1 = max(by - 2, 0), min(by + bh + 2, mask.shape[0])
    c0, c1 = max(bx - 2, 0), min(bx + bw + 2, mask.shape[1])
    crop = mask[r0:r1, c0:c1]
    g = build_graph(crop, spec.spur_factor, spec.merge_factor, deadline)
    if height is not None:
        g.height = height[r0:r1, c0:c1]
    n_end = sum(1 for nd in g.nodes.values() if not nd.junction)
    n_junc = sum(1 for nd in g.nodes.values() if nd.junction)
    if not g.branches:
        return Centreline(empty, False, n_end, n_junc, 0, 0, 0.0, g.width_px, np.zeros(0, int),
                          "no skeleton")
    deadline.check("skeleton graph")
    prior_rc = None
    if prior_uv is not None and len(prior_uv) >= 2 and np.all(np.isfinite(prior_uv)):
        prior_rc = np.column_stack([prior_uv[:, 1] - r0, prior_uv[:, 0] - c0])
    ok, walk, crossings, decided = resolve(g, spec, deadline, prior_rc)
    total_len = sum(b.length for b in g.branches.values()) + g.lost_px  # lost: never walked
    coverage = _chain_length(g, walk) / total_len if total_len > 0 else 0.0
    pts, tags = _walk_points(g, walk)
    pts, tags = _redraw_passages(g, pts, tags)
    # smooth at ~1 px spacing, then extend both ends to the caps
    uni, src = _resample_uniform(pts, 1.0)
    utag = tags[np.clip(np.round(src).astype(int), 0, len(tags) - 1)]
    uni = _smooth(uni, spec.smooth_px)
    half = 0.5 * g.width_px
    reach = max(2.0 * g.width_px, 6.0)
    first_end = walk[0]
    last_end = walk[-1]
    b0, b1 = g.branches[first_end[0]], g.branches[last_end[0]]
    start_node = b0.a if first_end[1] == 0 else b0.b
    end_node = b1.b if last_end[1] == 0 else b1.a
    head = _extend_end(uni, crop, half, reach, _end_reach(g, start_node))
    tail = _extend_end(uni[::-1], crop, half, reach, _end_reach(g, end_node))[::-1]
    # _extend_end returns its points far-to-near (cap centre first): the head goes in as it is
    pts = np.concatenate([head, uni, tail])
    tags = np.concatenate([np.full(len(head), -1), utag, np.full(len(tail), -1)])
    uv = np.column_stack([pts[:, 1] + c0, pts[:, 0] + r0])  # (row, col) -> (u, v)
    reason = "" if ok else f"no pairing gives one chain through all {len(g.branches)} branches"
    n_ropes = 1 if ok else _count_ropes(g, spec, deadline)
    if n_ropes > 1:
        reason = f"{n_ropes} ropes ({n_end} free ends), not one"
    return Centreline(
        points=uv, ok=ok, n_endpoints=n_end, n_junctions=n_junc, n_crossings=crossings,
        crossings_resolved=crossings if ok else 0, coverage=float(coverage),
        width_px=g.width_px, node_of_point=tags, reason=reason, n_ropes=n_ropes,
        prior_decided=decided,
        ends_at_junction=int(g.nodes[start_node].junction) + int(g.nodes[end_node].junction),
    )
