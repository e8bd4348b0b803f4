"""Mask -> skeleton graph: nodes (free ends, junction clusters) joined by ordered pixel branches.

The skeleton is cut at junction pixels (3+ branches by the crossing number); junction clusters
closer than a few rope widths are merged (an X-crossing often thins into two Y's), and short end
branches (spurs from a ragged silhouette) are pruned, as in mBEST and DLOFTBs.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from dlo_data.perception.budget import UNBOUNDED, Deadline
from dlo_data.perception.numeric import median, segment_lengths

# crossing number (0->1 transitions around the 8-neighbourhood) for every neighbour code
_OFFS = [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]  # circular order
_LUT_TRANS = np.array(
    [sum(((c >> k) & 1) == 0 and ((c >> ((k + 1) % 8)) & 1) == 1 for k in range(8))
     for c in range(256)], dtype=np.uint8)
_LUT_COUNT = np.array([bin(c).count("1") for c in range(256)], dtype=np.uint8)


@dataclass
class Branch:
    pixels: np.ndarray  # (K, 2) float (row, col), ordered from node `a` to node `b`
    a: int
    b: int
    length: float


@dataclass
class Node:
    centre: np.ndarray  # (row, col)
    junction: bool  # False: a free end of the skeleton
    pixels: list[tuple[int, int]] = field(default_factory=list)


@dataclass
class SkeletonGraph:
    nodes: dict[int, Node]
    branches: dict[int, Branch]
    width_px: float
    n_raw_endpoints: int
    n_raw_junctions: int
    lost_px: int = 0  # skeleton pixels no branch holds (walks that could not reach them)
    # measured surface height above the table in rope radii, the graph's pixels (NaN where
    # unknown); set by the tracer when depth is known: the upper strand of a crossing stands
    # one diameter higher than the lower one on both sides (centreline._half_level)
    height: np.ndarray | None = None

    def degree(self, n: int) -> int:
        return sum((b.a == n) + (b.b == n) for b in self.branches.values())

    def halves_by_node(self) -> dict[int, list[tuple[int, int]]]:
        """`incident(n)` of every node from one pass over the branches (the same lists, in
        the same order): a search over all junctions must not rescan every branch for each."""
        out: dict[int, list[tuple[int, int]]] = {}
        for i, b in self.branches.items():
            out.setdefault(b.a, []).append((i, 0))
            out.setdefault(b.b, []).append((i, 1))
        return out

    def incident(self, n: int) -> list[tuple[int, int]]:
        """Half-edges (branch id, 0 = its start / 1 = its end) touching node n."""
        out = []
        for i, b in self.branches.items():
            if b.a == n:
                out.append((i, 0))
            if b.b == n:
                out.append((i, 1))
        return out


_CODE_KERNEL = np.zeros((3, 3), np.float32)
for _k, (_dr, _dc) in enumerate(_OFFS):
    _CODE_KERNEL[1 + _dr, 1 + _dc] = 1 << _k


def _neighbour_code(skel: np.ndarray) -> np.ndarray:
    """8-bit code of each pixel's skeleton neighbours (bit k: neighbour _OFFS[k]).

    One cv2.filter2D pass (a correlation with the bit weights, exact in float, outside = 0)
    instead of eight shifted ORs over a padded copy: the same codes, a fraction of the time."""
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    s8 = skel.view(np.uint8) if skel.dtype == np.bool_ else skel.astype(np.uint8)
    return cv2.filter2D(s8, cv2.CV_8U, _CODE_KERNEL, borderType=cv2.BORDER_CONSTANT)


def _label8(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected labels of a bool mask, numbered like scipy.ndimage.label (first pixel in
    raster order), by OpenCV's pixel-scan SAUF algorithm: the same arrays, a third of the time."""
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    m8 = mask.view(np.uint8) if mask.dtype == np.bool_ and mask.flags.c_contiguous \
        else np.ascontiguousarray(mask, dtype=np.uint8)
    algo = getattr(cv2, "CCL_SAUF", None)
    if algo is None or not hasattr(cv2, "connectedComponentsWithAlgorithm"):
        from scipy import ndimage as ndi

        lab, n = ndi.label(mask, np.ones((3, 3)))
        return lab, int(n)
    n, lab = cv2.connectedComponentsWithAlgorithm(m8, 8, cv2.CV_32S, algo)
    return lab, int(n) - 1


_WALK_ORDER = ((-1, 0), (0, 1), (1, 0), (0, -1), (-1, 1), (1, 1), (1, -1), (-1, -1))


def _walk(pixels: set[int], start: int, stride: int) -> list[int]:
    """Order the pixels of a thin branch from `start`, preferring 4-neighbours (staircases).

    Pixels are ids r * stride + c with stride > width + 1, so a neighbour's id is the pixel's
    plus a fixed step and no step wraps onto a pixel of another row: one int set lookup per
    neighbour instead of building and hashing tuples (the walk visits every skeleton pixel)."""
    s0, s1, s2, s3, s4, s5, s6, s7 = (dr * stride + dc for dr, dc in _WALK_ORDER)
    left = set(pixels)
    left.discard(start)
    path = [start]
    append, remove = path.append, left.remove
    cur = start
    while True:  # the neighbour tests unrolled, in _WALK_ORDER (a fifth faster than a loop)
        if (q := cur + s0) in left or (q := cur + s1) in left or (q := cur + s2) in left \
                or (q := cur + s3) in left or (q := cur + s4) in left \
                or (q := cur + s5) in left or (q := cur + s6) in left or (q := cur + s7) in left:
            remove(q)
            append(q)
            cur = q
        else:
            return path


def _length(p: np.ndarray) -> float:
    return float(segment_lengths(p).sum()) if len(p) > 1 else 0.0


def build_graph(mask: np.ndarray, spur_factor: float = 2.0, merge_factor: float = 2.0,
                deadline: Deadline = UNBOUNDED) -> SkeletonGraph:
    """Skeletonise `mask` and return its pruned graph (pixel coords are those of `mask`)."""

    from dlo_data.perception._deps import require

    morph = require("skimage.morphology", "scikit-image")
    cv2 = require("cv2", "opencv-python-headless")
    skel = morph.skeletonize(mask)
    deadline.check("skeletonisation")
    dt = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    sk_dt = dt[skel]
    width = float(2 * median(sk_dt)) if len(sk_dt) else 1.0
    code = _neighbour_code(skel)
    # 256-entry tables by cv2.LUT (one pass) instead of NumPy fancy indexing, 0 off the skeleton
    s8 = skel.view(np.uint8) if skel.dtype == np.bool_ else skel.astype(np.uint8)
    trans = cv2.LUT(code, _LUT_TRANS) * s8
    count = cv2.LUT(code, _LUT_COUNT) * s8
    junction = skel & (trans >= 3)
    endpoint = skel & ((trans == 1) & (count <= 2) | (count == 1))
    n_raw_end = int(endpoint.sum())
    n_raw_junc = len(_components_of(junction, skel.shape[1] + 2))

    # A segment can hold a junction the crossing number misses (a small blob of skeleton
    # pixels): the walk then leaves part of it behind. Such a pixel becomes a junction and the
    # graph is rebuilt, so no stretch of rope silently drops out (issue 22, point 5).
    for _ in range(8):
        nodes, branches, hidden, lost = _nodes_and_branches(skel, junction, count, deadline)
        if not hidden:
            break
        for p in hidden:
            junction[p] = True
    g = SkeletonGraph(nodes, branches, width, n_raw_end, n_raw_junc, lost)
    _merge_near_junctions(g, 1.0 * width, deadline)
    _merge_close_junctions(g, merge_factor * width, deadline)
    _prune_spurs(g, spur_factor * width)
    return g


def _components8(ids: list[int], stride: int) -> list[list[int]]:
    """8-connected components of a few pixels given as ids r * stride + c in raster order
    (stride > width + 1, see `_walk`), each component's ids in raster order, components in
    the order of their first pixel: what `_label8` numbers 1, 2, ...

    Union-find over the pixels alone: junction and node pixels are a few dozen in a frame, and
    labelling the whole skeleton box for them (twice, plus once for the junction count) cost
    more than the rest of the graph building."""
    parent: dict[int, int] = {}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    back = (-stride - 1, -stride, -stride + 1, -1)  # neighbours earlier in raster order
    for p in ids:
        parent[p] = p
        for d in back:
            q = p + d
            if q in parent:
                rp, rq = find(p), find(q)
                if rp != rq:  # the root is the smallest id: the component's first pixel
                    parent[max(rp, rq)] = min(rp, rq)
    groups: dict[int, list[int]] = {}
    for p in ids:
        groups.setdefault(find(p), []).append(p)
    return list(groups.values())


_FEW_PX = 4096  # above this many pixels OpenCV's labelling is cheaper than union-find


def _components_of(mask: np.ndarray, stride: int) -> list[list[int]]:
    """`_components8` of a mask's pixels (OpenCV's labelling where there are many)."""
    H, W = mask.shape
    flat = np.flatnonzero(mask)
    r, c = np.divmod(flat, W)
    ids = r * stride + c
    if len(flat) <= _FEW_PX:
        return _components8(ids.tolist(), stride)
    lab, n = _label8(mask)
    return [g.tolist() for g in _by_label(ids, lab.ravel()[flat], n)]


def _by_label(values: np.ndarray, labels: np.ndarray, n: int) -> list[np.ndarray]:
    """values grouped by their labels 1..n (each group in its given order): one stable sort
    instead of a scan of the label image per label."""
    if n == 0:
        return []
    order = np.argsort(labels, kind="stable")
    cuts = np.cumsum(np.bincount(labels, minlength=n + 1)[1:])[:-1]
    return np.split(values[order], cuts)


def _nodes_and_branches(skel: np.ndarray, junction: np.ndarray, count: np.ndarray,
                        deadline: Deadline):
    """Nodes and branches of the skeleton cut at `junction`; plus the pixels where a walk had
    to leave part of its segment behind (hidden junctions) and how many pixels it left."""

    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    # node regions: junction pixels grown by one pixel along the skeleton
    grown = cv2.dilate(junction.view(np.uint8), np.ones((3, 3), np.uint8),
                       borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool) & skel
    H, W = skel.shape
    stride = W + 2  # pixel ids r * stride + c (see _walk)
    node_px = _components_of(grown, stride)
    node_at: dict[int, int] = {}  # pixel id -> node label, for the node pixels only
    n_nodes = len(node_px)
    rest = skel & ~grown
    seg_lab, n_seg = _label8(rest)
    rest_count = cv2.LUT(_neighbour_code(rest), _LUT_COUNT)

    nodes: dict[int, Node] = {}
    for k, px in enumerate(node_px, start=1):
        rr, cc = np.divmod(np.asarray(px), stride)
        pix = list(zip(rr.tolist(), cc.tolist()))
        nodes[k] = Node(np.array([rr.mean(), cc.mean()]), True, pix)
        node_at.update(dict.fromkeys(px, k))
    next_id = n_nodes + 1
    branches: dict[int, Branch] = {}
    hidden: list[tuple[int, int]] = []
    lost = 0
    # every segment's pixels in raster order, segments by label, from one pass over the mask
    flat = np.flatnonzero(rest)
    seg_flat = _by_label(flat, seg_lab.ravel()[flat], n_seg)
    steps8 = tuple(dr * stride + dc for dr, dc in _OFFS)

    def touching(p: tuple[int, int]) -> int:
        """The first node label among p's 8 neighbours (in _OFFS order), 0 if none; ids
        off the image never hold a node."""
        pid = p[0] * stride + p[1]
        for d in steps8:
            t = node_at.get(pid + d)
            if t:
                return t
        return 0

    for k, fl in enumerate(seg_flat, start=1):
        if k % 32 == 0:
            deadline.check("skeleton graph")
        rr, cc = np.divmod(fl, W)
        pix = set((rr * stride + cc).tolist())

        # free ends of the segment first, one touching a node before the others
        sel = rest_count[rr, cc] <= 1
        ends = list(zip(rr[sel].tolist(), cc[sel].tolist()))
        if not ends:  # a closed ring without junctions: cut it anywhere
            ends = [min(zip(rr.tolist(), cc.tolist()))]
        ends.sort(key=lambda p: -touching(p))
        path = _walk(pix, ends[0][0] * stride + ends[0][1], stride)
        if len(path) < len(pix) * 0.5 and len(ends) > 1:
            path = _walk(pix, ends[1][0] * stride + ends[1][1], stride)
        if len(path) < len(pix):
            left = pix.difference(path)
            lost += len(left)
            if len(left) >= 3:  # a branch, not a staircase corner
                at = [divmod(q, stride) for q in path
                      if any(q + dr * stride + dc in left for dr, dc in _OFFS)]
                hidden.append(max(at, key=lambda q: count[q]))
        ids_arr = np.asarray(path)
        arr = np.column_stack([ids_arr // stride, ids_arr % stride]).astype(np.float64)
        ends_rc = (divmod(path[0], stride), divmod(path[-1], stride))
        ids = []
        for p in ends_rc:
            t = touching(p)
            if t == 0:
                nodes[next_id] = Node(np.asarray(p, dtype=np.float64), False, [p])
                t = next_id
                next_id += 1
            ids.append(t)
        if len(path) == 1 and ids[0] != ids[1] and not nodes[ids[1]].junction:
            del nodes[ids[1]]
            ids[1] = ids[0]
        # join the branch to its nodes' centres so lengths and directions see the gap
        pts = [arr]
        if nodes[ids[0]].junction:
            pts.insert(0, nodes[ids[0]].centre[None, :])
        if nodes[ids[1]].junction:
            pts.append(nodes[ids[1]].centre[None, :])
        arr = np.concatenate(pts)
        branches[len(branches) + 1] = Branch(arr, ids[0], ids[1], _length(arr))
    return nodes, branches, hidden, lost


def _incidence(g: SkeletonGraph) -> dict[int, set[int]]:
    """Node -> ids of the branches touching it (a loop once), from one pass over the branches.

    The merges and the pruning below update it as they go, so a merge costs the degree of the
    nodes it joins instead of a scan of every branch (a cluttered frame has thousands)."""
    inc: dict[int, set[int]] = {n: set() for n in g.nodes}
    for i, b in g.branches.items():
        inc.setdefault(b.a, set()).add(i)
        inc.setdefault(b.b, set()).add(i)
    return inc


def _merge_nodes(g: SkeletonGraph, keep: int, gone: int, inc: dict[int, set[int]]) -> None:
    """Node `gone` into `keep`: pixels pooled, centre their weighted mean, branches relabelled
    and re-based on the new centre. `inc` (`_incidence`, kept up to date here) names the
    branches to touch: a merge costs the two nodes' degrees, not a scan of every branch."""
    na, nb = g.nodes[keep], g.nodes[gone]
    wa, wb = len(na.pixels), len(nb.pixels)
    na.pixels += nb.pixels
    na.centre = (na.centre * wa + nb.centre * wb) / (wa + wb)
    ids = inc.pop(gone, set())
    for i in ids:
        other = g.branches[i]
        if other.a == gone:
            other.a = keep
        if other.b == gone:
            other.b = keep
    del g.nodes[gone]
    mine = inc.setdefault(keep, set())
    mine |= ids
    _rebase(g, keep, [g.branches[i] for i in mine])


_GRID_NEIGHBOURS = tuple((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1))


def _merge_near_junctions(g: SkeletonGraph, max_dist: float,
                          deadline: Deadline = UNBOUNDED) -> None:
    """Junction clusters a rope width apart are one crossing, joined by a branch or not.

    The rule is sequential: take the first pair of junctions (in node order) closer than
    `max_dist`, merge the later into the earlier (whose centre moves to their weighted mean),
    repeat. Rescanning every pair after each merge was quadratic in the junctions per merge (a
    cluttered 4000 x 3000 photo ran > 420 s here, issue 37); this gives the same merges in the
    same order with a grid of `max_dist` cells: a merge moves one centre, so only pairs with
    that node can become the first pair, and nodes before the scan position stay settled.
    """
    js = [n for n, nd in g.nodes.items() if nd.junction]
    if len(js) < 2 or not max_dist > 0:
        return
    pos = {n: k for k, n in enumerate(js)}
    cell = float(max_dist)
    grid: dict[tuple[int, int], set[int]] = {}
    where: dict[int, tuple[int, int]] = {}
    nodes = g.nodes
    inc = _incidence(g)

    def place(n: int) -> None:
        c = nodes[n].centre
        k = (math.floor(c[0] / cell), math.floor(c[1] / cell))
        where[n] = k
        grid.setdefault(k, set()).add(n)

    def unplace(n: int) -> None:
        grid[where.pop(n)].discard(n)

    for n in js:
        place(n)

    def nearest_in_order(n: int, later: bool) -> int | None:
        """The first junction (node order) after (`later`) or before n nearer than max_dist."""
        c = nodes[n].centre
        r, s = where[n]
        pn = pos[n]
        best = None
        for dr, dc in _GRID_NEIGHBOURS:
            for m in grid.get((r + dr, s + dc), ()):
                pm = pos[m]
                if pm == pn or (pm > pn) != later or (best is not None and pm >= pos[best]):
                    continue
                # the same arithmetic as the pairwise rescan (earlier node's centre first)
                d = nodes[n].centre - nodes[m].centre if later else nodes[m].centre - c
                if np.linalg.norm(d) < max_dist:
                    best = m
        return best

    def merge(keep: int, gone: int) -> None:
        unplace(keep)
        unplace(gone)
        _merge_nodes(g, keep, gone, inc)
        place(keep)

    work = 0
    for n in js:
        if n not in nodes:
            continue
        k = n
        while True:
            work += 1
            if work % 64 == 0:
                deadline.check("merging junctions")
            p = nearest_in_order(k, later=False)  # only after k moved: (p, k) is now first
            if p is not None:
                merge(p, k)
                k = p
                continue
            q = nearest_in_order(k, later=True)
            if q is None:
                break
            merge(k, q)


def _merge_close_junctions(g: SkeletonGraph, max_len: float,
                           deadline: Deadline = UNBOUNDED) -> None:
    """Contract short branches between two junctions: the two Y's of one X become one node.

    Sequential like the rule it replaces (the first such branch in branch order, again after
    every contraction), kept in a heap of branch positions: a contraction changes only the
    branches of the merged node, so only they are re-examined (no rescan of every branch)."""
    order = {i: k for k, i in enumerate(g.branches)}
    inc = _incidence(g)

    def short(i: int) -> bool:
        b = g.branches.get(i)
        return b is not None and b.a != b.b and g.nodes[b.a].junction \
            and g.nodes[b.b].junction and b.length < max_len

    heap = [order[i] for i in g.branches if short(i)]
    by_pos = list(g.branches)
    heapq.heapify(heap)
    work = 0
    while heap:
        i = by_pos[heapq.heappop(heap)]
        if not short(i):
            continue
        work += 1
        if work % 64 == 0:
            deadline.check("merging junctions")
        b = g.branches.pop(i)
        inc[b.a].discard(i)
        inc[b.b].discard(i)
        _merge_nodes(g, b.a, b.b, inc)
        for j in inc[b.a]:
            if short(j):
                heapq.heappush(heap, order[j])


def _rebase(g: SkeletonGraph, n: int, touching: list[Branch]) -> None:
    """Make the branches touching junction n (`touching`) start/end exactly at its centre."""
    c = g.nodes[n].centre
    for b in touching:
        if b.a != n and b.b != n:
            continue  # pixels unchanged: its length stands (it is _length(pixels) already)
        if b.a == n:
            b.pixels = b.pixels.copy()
            b.pixels[0] = c
        if b.b == n:
            b.pixels = b.pixels.copy()
            b.pixels[-1] = c
        b.length = _length(b.pixels)


def _prune_spurs(g: SkeletonGraph, max_len: float) -> None:
    """Drop short branches from a free end to a junction, and tiny isolated bits."""
    for _ in range(4):
        removed = False
        for i, b in list(g.branches.items()):
            if len(g.branches) <= 1:
                return
            free_a = not g.nodes[b.a].junction
            free_b = not g.nodes[b.b].junction
            spur = (free_a != free_b) and b.length < max_len
            speck = free_a and free_b and b.length < max_len
            tiny_loop = b.a == b.b and b.length < 2.0 * max_len
            if spur or speck or tiny_loop:
                del g.branches[i]
                for n in {b.a, b.b}:
                    if not g.nodes[n].junction:
                        del g.nodes[n]
                removed = True
        # a junction left with 2 branches is just a bend; with 1 it is a free end now.
        # Degrees from one pass (a dissolve keeps every other node's degree: the joined branch
        # has the two outer ends of the two it replaces), incidence kept up to date by
        # _dissolve: no scan of every branch per junction (clutter has thousands of each)
        inc = _incidence(g)
        order = {i: k for k, i in enumerate(g.branches)}
        for n in [n for n, nd in g.nodes.items() if nd.junction]:
            deg = sum((g.branches[i].a == n) + (g.branches[i].b == n) for i in inc.get(n, ()))
            if deg == 0:
                del g.nodes[n]
            elif deg == 1:
                g.nodes[n].junction = False
            elif deg == 2:
                _dissolve(g, n, inc, order)
        if not removed:
            return


def _dissolve(g: SkeletonGraph, n: int, inc: dict[int, set[int]], order: dict[int, int]
              ) -> None:
    """Join the two branches through a degree-2 node into one (`inc`: `_incidence`, updated;
    `order`: branch positions, so the half-edges come in `SkeletonGraph.incident`'s order)."""
    halves = []
    for i in sorted(inc.get(n, ()), key=order.__getitem__):
        b = g.branches[i]
        if b.a == n:
            halves.append((i, 0))
        if b.b == n:
            halves.append((i, 1))
    if len(halves) != 2 or halves[0][0] == halves[1][0]:
        return  # a loop through n: leave it
    (i, si), (j, sj) = halves
    bi, bj = g.branches[i], g.branches[j]
    pi = bi.pixels if si == 1 else bi.pixels[::-1]  # ends at n
    pj = bj.pixels if sj == 0 else bj.pixels[::-1]  # starts at n
    start = bi.a if si == 1 else bi.b
    end = bj.b if sj == 0 else bj.a
    pts = np.concatenate([pi, pj[1:]])
    del g.branches[j]
    g.branches[i] = Branch(pts, start, end, _length(pts))
    del g.nodes[n]
    del inc[n]
    for m in (bj.a, bj.b):
        if m != n:
            inc[m].discard(j)
    for m in (start, end):
        inc[m].add(i)
