"""Ordered centreline of a rope mask: skeleton graph -> crossing resolution -> one chain.

At every junction the branches are paired by direction continuity (least bending). The global
rule of PERCEPTION.md comes first: among the pairings of all junctions, only those that make one
open chain covering every branch are acceptable, and of those the least total bending wins (the
per-junction optimum is tried first: when it is already one chain it is the global optimum).
The chain's ends are then extended along their tangents to the mask's end caps, and the pixel
path is smoothed for sub-pixel accuracy.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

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

    @property
    def length_px(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


def _direction(g: SkeletonGraph, half: tuple[int, int], reach: float) -> np.ndarray:
    """Unit direction of a branch leaving its node, averaged over `reach` pixels."""
    i, side = half
    p = g.branches[i].pixels
    if side == 1:
        p = p[::-1]
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k0 = int(np.searchsorted(cum, min(0.5 * reach, cum[-1] * 0.3)))
    k1 = int(np.searchsorted(cum, min(1.5 * reach, cum[-1])))
    k1 = min(max(k1, k0 + 1), len(p) - 1)
    k0 = min(k0, k1 - 1) if k1 > 0 else 0
    d = p[k1] - p[k0] if k1 > k0 else p[-1] - p[0]
    n = np.linalg.norm(d)
    return d / n if n > 0 else np.zeros(2)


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


def _node_options(g: SkeletonGraph, n: int, reach: float) -> list[tuple[float, list, list]]:
    halves = g.incident(n)
    dirs = {h: _direction(g, h, reach) for h in halves}
    opts = []
    for pairs, single in _matchings(halves, len(halves) % 2):
        cost = sum(float(np.arccos(np.clip(-dirs[a] @ dirs[b], -1, 1))) for a, b in pairs)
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


def _resolve_once(g: SkeletonGraph, spec: CentrelineSpec):
    junctions = [n for n, nd in g.nodes.items() if nd.junction]
    reach = max(1.5 * g.width_px, 6.0)
    options = [_node_options(g, n, reach) for n in junctions]
    best = [o[0] for o in options]
    valid, chains = _evaluate(g, best)
    best_cost = sum(c[0] for c in best)
    if not valid:
        sizes = [len(o) for o in options]
        total = int(np.prod(sizes)) if sizes else 1
        best_cost = np.inf
        if total <= spec.max_combinations:
            for combo in itertools.product(*options):
                cost = sum(c[0] for c in combo)
                if cost >= best_cost:
                    continue
                ok, ch = _evaluate(g, list(combo))
                if ok:
                    best_cost, best, valid, chains = cost, list(combo), True, ch
    return valid, best, chains, best_cost, options


def resolve(g: SkeletonGraph, spec: CentrelineSpec) -> tuple[bool, list[tuple[int, int]], int]:
    """Pick junction pairings; returns (one chain?, the walk, crossings passed twice).

    When no pairing gives one chain, a branch joining two odd junctions may be one that two
    strands share (a shallow crossing, or strands lying side by side): it is then walked twice.
    """
    valid, best, chains, _, options = _resolve_once(g, spec)
    if not valid:
        odd = {n for n, nd in g.nodes.items() if nd.junction and g.degree(n) % 2 == 1}
        shared = sorted((b.length, i) for i, b in g.branches.items()
                        if b.a != b.b and b.a in odd and b.b in odd)
        for _, i in shared[:6]:  # shortest first: the likeliest shared stretch
            b = g.branches[i]
            dup = max(g.branches) + 1
            g.branches[dup] = type(b)(b.pixels, b.a, b.b, b.length)
            ok, choice, ch, _, _ = _resolve_once(g, spec)
            if ok:
                valid, best, chains = True, choice, ch
                break
            del g.branches[dup]
    if not valid:  # fall back to the longest open chain of the least-bending pairing
        _, chains = _evaluate(g, [o[0] for o in options])
        open_chains = [c for c in chains if c[0]] or chains
        walk = max(open_chains, key=lambda c: _chain_length(g, c[1]))[1]
        return False, walk, 0
    crossings = sum(1 for c in best if len(c[1]) >= 2)
    return True, chains[0][1], crossings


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
                near = np.linalg.norm(p - c, axis=1) < 0.75 * g.width_px
                # only the run of points next to that end
                run = np.cumprod(near[sl]).astype(bool)
                tag[sl][run] = node
        if pts:
            p, tag = p[1:], tag[1:]  # the shared node centre
        pts.append(p)
        tags.append(tag)
    return np.concatenate(pts), np.concatenate(tags)


def _resample_uniform(p: np.ndarray, step: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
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


def _extend_end(p: np.ndarray, mask: np.ndarray, half_width: float, reach: float) -> np.ndarray:
    """Points to add before p[0] so the chain ends at the cap centre of the mask's end."""
    H, W = mask.shape
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = min(int(np.searchsorted(cum, reach)), len(p) - 1)
    if k == 0:
        return p[:0]
    t = p[0] - p[k]
    t /= np.linalg.norm(t)
    e = 0.0
    border = False
    while e < 4 * half_width + 2:
        q = p[0] + (e + 0.5) * t
        r, c = int(round(q[0])), int(round(q[1]))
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


def trace_centreline(mask: np.ndarray, spec: CentrelineSpec | None = None) -> Centreline:
    """Ordered centreline (u, v) of the rope in a boolean mask; see the module docstring."""
    spec = spec or CentrelineSpec()
    empty = np.zeros((0, 2))
    if not mask.any():
        return Centreline(empty, False, 0, 0, 0, 0, 0.0, 0.0, np.zeros(0, int), "empty mask")
    rows, cols = np.nonzero(mask)
    r0, r1 = max(rows.min() - 2, 0), min(rows.max() + 3, mask.shape[0])
    c0, c1 = max(cols.min() - 2, 0), min(cols.max() + 3, mask.shape[1])
    crop = mask[r0:r1, c0:c1]
    g = build_graph(crop, spec.spur_factor, spec.merge_factor)
    n_end = sum(1 for nd in g.nodes.values() if not nd.junction)
    n_junc = sum(1 for nd in g.nodes.values() if nd.junction)
    if not g.branches:
        return Centreline(empty, False, n_end, n_junc, 0, 0, 0.0, g.width_px, np.zeros(0, int),
                          "no skeleton")
    ok, walk, crossings = resolve(g, spec)
    total_len = sum(b.length for b in g.branches.values())
    coverage = _chain_length(g, walk) / total_len if total_len > 0 else 0.0
    pts, tags = _walk_points(g, walk)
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
    head = _extend_end(uni, crop, half, reach) if not g.nodes[start_node].junction else uni[:0]
    tail = (_extend_end(uni[::-1], crop, half, reach)[::-1]
            if not g.nodes[end_node].junction else uni[:0])
    pts = np.concatenate([head[::-1], uni, tail])
    tags = np.concatenate([np.full(len(head), -1), utag, np.full(len(tail), -1)])
    uv = np.column_stack([pts[:, 1] + c0, pts[:, 0] + r0])  # (row, col) -> (u, v)
    reason = "" if ok else f"no pairing gives one chain through all {len(g.branches)} branches"
    return Centreline(
        points=uv, ok=ok, n_endpoints=n_end, n_junctions=n_junc, n_crossings=crossings,
        crossings_resolved=crossings if ok else 0, coverage=float(coverage),
        width_px=g.width_px, node_of_point=tags, reason=reason,
    )
