"""Per-frame quality report: what perception saw and whether its state can be trusted.

`status` is the verdict the store keeps (`perception_status`: ok / warn / fail) and `score` the
number in [0, 1] (`perception_quality`); the other fields say why, so a rejected frame can be
explained in the ingest summary.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from dlo_data.perception.profile import QualitySpec

STATUSES = ("ok", "warn", "fail")


@dataclass
class FrameQuality:
    status: str  # ok / warn / fail
    reason: str  # why not ok ("" when ok)
    score: float  # [0, 1]
    backend: str
    backend_score: float
    mask_area_px: int
    mask_components: int
    n_endpoints: int
    n_junctions: int
    n_crossings: int
    crossings_resolved: int
    traversed: bool  # one chain end to end through every skeleton branch
    chain_coverage: float
    length_m: float  # 3D length of the rope seen, end caps included
    nominal_length_m: float
    length_error: float  # relative to nominal; 0 if the nominal is unknown
    valid_depth_share: float  # chain points with measured depth (not missing, not occluded)
    lifted_share: float  # chain points placed by measured depth rather than the table plane
    seconds: float = 0.0
    n_ropes: int = 1  # ropes seen (free-end pairs, unjoinable pieces, length); 2+ is a fail
    flat_share: float = 0.0  # chain points whose measured surface is the table's (selfcheck.py)
    width_ratio: float = 1.0  # mask width along the chain / the rope's width there
    prior_decided: int = 0  # 1 when the previous frame's state settled the crossing pairing
    jump_m: float = 0.0  # median point distance from the previous accepted state (tracking)
    crossing_doubt: str = ""  # why the depth disagrees with the trace's crossings (crossings.py)
    depth_crossings: int = 0  # self-crossings of the traced chain the depth check looked at
    raised_patches: int = 0  # mask patches a strand above a lying one (a crossing's top)
    ends_at_junction: int = 0  # chain ends the trace left on a junction (a rope end at a
    # crossing, read as a T: where the end lies is not known to a rope width)

    def to_dict(self) -> dict:
        return asdict(self)


def assess(q: FrameQuality, spec: QualitySpec) -> FrameQuality:
    """Fill status, reason and score of a report from its measurements."""
    fails, warns = [], []
    if q.mask_area_px == 0:
        fails.append("no rope found in the mask")
    if q.n_ropes > 1:
        fails.append(f"{q.n_ropes} ropes in view, not one")
    if not q.traversed:
        (fails if q.chain_coverage < spec.coverage_fail else warns).append(
            f"no single chain through the skeleton (coverage {q.chain_coverage:.2f})")
    elif q.chain_coverage < spec.coverage_warn:
        warns.append(f"chain covers {q.chain_coverage:.2f} of the skeleton")
    crossed = q.n_junctions > 0 or q.depth_crossings > 0 or q.raised_patches > 0
    if spec.crossing_check and crossed:
        if q.crossing_doubt:
            fails.append(f"crossing not resolved with confidence: {q.crossing_doubt}")
        if not q.traversed and q.chain_coverage >= spec.coverage_fail:
            fails.append("a crossing splits the skeleton into more than one chain")
        if q.nominal_length_m > 0 and spec.length_fail >= q.length_error \
                > spec.crossing_length_fail:
            fails.append(f"length {q.length_m:.3f} m vs nominal {q.nominal_length_m:.3f} m "
                         "with a crossing (a strand cut short or walked twice)")
    if spec.crossing_check and q.nominal_length_m > 0 and spec.length_fail >= q.length_error \
            > 4 * spec.crossing_length_fail and not crossed:
        fails.append(f"length {q.length_m:.3f} m vs nominal {q.nominal_length_m:.3f} m "
                     "(an end cut short or a stretch walked twice)")
    if q.nominal_length_m > 0:
        if q.length_error > spec.length_fail:
            fails.append(f"length {q.length_m:.3f} m vs nominal {q.nominal_length_m:.3f} m")
        elif q.length_error > spec.length_warn:
            warns.append(f"length {q.length_m:.3f} m vs nominal {q.nominal_length_m:.3f} m")
    if q.flat_share > spec.flat_share_fail:
        fails.append(f"{q.flat_share:.0%} of the chain lies flat on the table (texture, not rope)")
    if not spec.width_ratio_min <= q.width_ratio <= spec.width_ratio_max:
        fails.append(f"mask is {q.width_ratio:.2f}x the rope's width along the chain")
    if q.valid_depth_share < spec.valid_depth_warn:
        warns.append(f"only {q.valid_depth_share:.0%} of the chain has valid depth")
    if q.backend_score < 0.2:
        warns.append(f"{q.backend} backend score {q.backend_score:.2f}")
    q.status = "fail" if fails else ("warn" if warns else "ok")
    q.reason = "; ".join(fails + warns)
    score = q.chain_coverage * (1.0 if q.traversed else 0.5)
    score *= math.exp(-q.length_error / 0.1) * min(1.0, 0.5 + q.backend_score)
    q.score = float(max(0.0, min(1.0, score)))
    return q
