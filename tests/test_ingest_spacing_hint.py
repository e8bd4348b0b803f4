"""A spacing failure on a rope of the right segment length says which tolerance would admit the
state (10 Obi feature points bent sharply and resampled gave 3.6 mm chords of a 7.2 mm rope,
and the message only named the key)."""

from __future__ import annotations

import numpy as np

from dlo_data.ingest.state_rules import rule_hint
from dlo_data.records import ActionRules


def test_the_hint_gives_the_tolerance_this_state_needs():
    rules = ActionRules.permissive()  # 10 mm, +/- 50 %
    s = np.zeros((70, 3))
    s[:, 0] = 0.01 * np.arange(70)
    s[40:, 0] -= 0.0064  # one chord of 3.6 mm: 64 % short
    hint = rule_hint("spacing", s, rules)
    assert "spacing_tolerance" in hint and "--spacing-tolerance" in hint
    assert "this state needs at least 0.65" in hint
