"""Notes on a recording that was kept: things that look wrong but reject nothing.

A motion-capture or simulator frame whose table is not at z = 0 (a Vicon room frame puts the
table top 0.76 m up) passes every state rule, since a lifted rope is legal, and was stored as a
rope floating over the table without a word. When not one point of any kept state comes within
`FLOATING_Z_M` of z = 0, the recording is kept and a note names the `--z-offset` that would put
its lowest point on the table; the note is printed in the closing table, given in `--json`
(`notes`) and kept in the manifest (`note:table_height` events).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dlo_data.records import EpisodeRecord

FLOATING_Z_M = 0.1  # a rope on a table has some point within this of z = 0 in some state


def recording_notes(episodes: Sequence[EpisodeRecord]) -> list[tuple[str, str]]:
    """(kind, message) notes on one recording's kept episodes (after units and z offset)."""
    if not episodes:
        return []
    lowest = min(float(np.min(np.asarray(ep.states)[..., 2])) for ep in episodes)
    if lowest <= FLOATING_Z_M:
        return []
    return [("table_height", (
        f"the rope's lowest point over the whole recording is {lowest * 1000:.0f} mm above "
        "z = 0, where the schema puts the table; if the recording's table is not at z = 0, "
        f"pass --z-offset {-lowest:.3f} (rope-profile key z_offset) to put its lowest point "
        "on the table (plus the rope's radius if the points are its centre line)"))]
