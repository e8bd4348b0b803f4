"""Notes on a recording that was kept: things that look wrong but reject nothing.

A motion-capture or simulator frame whose table is not at z = 0 (a Vicon room frame puts the
table top 0.76 m up) passes every state rule, since a lifted rope is legal, and was stored as a
rope floating over the table without a word. When not one point of any kept state comes within
`FLOATING_Z_M` of z = 0, the recording is kept and a note names the `--z-offset` that would put
its lowest point on the table. When the kept states' median point spacing differs from the
rules' `segment_length` by more than `SPACING_NOTE` (the 10 mm default left in place for a
resampled 0.6 m rope: 8.7 mm), a note gives the `--segment-length` to pass, so the dataset's
recorded rules describe its rope. Notes are printed in the closing table, given in `--json`
(`notes`) and kept in the manifest (`note:table_height` events).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dlo_data.records import ActionRules, EpisodeRecord

FLOATING_Z_M = 0.1  # a rope on a table has some point within this of z = 0 in some state
SPACING_NOTE = 0.1  # relative difference of median spacing and segment_length worth a note


def recording_notes(episodes: Sequence[EpisodeRecord],
                    rules: ActionRules | None = None) -> list[tuple[str, str]]:
    """(kind, message) notes on one recording's kept episodes (after units and z offset)."""
    if not episodes:
        return []
    out = []
    if rules is not None:
        spacing = float(np.median(np.concatenate([np.linalg.norm(np.diff(
            np.asarray(ep.states, np.float64), axis=1), axis=2).ravel() for ep in episodes])))
        if abs(spacing - rules.segment_length) > SPACING_NOTE * rules.segment_length:
            out.append(("segment_length", (
                f"the kept states' median point spacing is {spacing * 1000:.2f} mm, the rules' "
                f"segment_length {rules.segment_length * 1000:g} mm: if this rope's points are "
                f"{spacing * 1000:.2f} mm apart, pass --segment-length {spacing:.5g} "
                "(rope-profile key segment_length) so the dataset's rules describe it")))
    lowest = min(float(np.min(np.asarray(ep.states)[..., 2])) for ep in episodes)
    if lowest <= FLOATING_Z_M:
        return out
    return out + [("table_height", (
        f"the rope's lowest point over the whole recording is {lowest * 1000:.0f} mm above "
        "z = 0, where the schema puts the table; if the recording's table is not at z = 0, "
        f"pass --z-offset {-lowest:.3f} (rope-profile key z_offset) to put its lowest point "
        "on the table (plus the rope's radius if the points are its centre line)"))]
