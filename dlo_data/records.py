"""The in-memory episode record every producer yields and only the store writes.

An episode of T transitions holds T+1 states (T+1, 70, 3) float32 and T bimanual actions in the
paper's form (Sec. III): per hand an activity flag, a grasp index and an in-plane delta. Hand 0 is
left, hand 1 right. An idle hand is stored as index 0 and delta (0, 0), never as a far target.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dlo_data.actions import ActionLaw
from dlo_data.schema import N_SEGMENTS

_PAPER_LAW = ActionLaw()

LEFT, RIGHT = 0, 1

# Per-transition diagnostics: name -> per-row shape. Missing ones are written as null.
DIAGNOSTIC_SHAPES: dict[str, tuple[int, ...]] = {
    "settle_time": (),
    "settle_timed_out": (),
    "max_motion": (),
    "left_release_pos": (3,),
    "left_settled_pos": (3,),
    "left_target_error": (),
    "right_release_pos": (3,),
    "right_settled_pos": (3,),
    "right_target_error": (),
}
# Per-state quality columns (real data); missing ones are written as null.
QUALITY_FIELDS = ("perception_quality", "perception_status")


@dataclass
class ActionRules:
    """Bounds an episode's actions and states must respect; recorded in the manifest.

    Defaults are the paper's action law (docs/findings.md, 'The action law'): 70 segments of
    0.01 m, |delta| in [5, 30] mm, bimanual grasps at least 10 segments apart.
    """

    n_segments: int = N_SEGMENTS
    delta_min: float = _PAPER_LAW.delta_min  # the action law's bounds, written once there
    delta_max: float = _PAPER_LAW.delta_max
    min_bimanual_gap: int = _PAPER_LAW.min_bimanual_gap
    segment_length: float = 0.01
    spacing_tolerance: float = 0.02  # relative: neighbour spacing within 2 % of segment_length
    table_z_min: float = -0.001  # a segment centre below this (m) is under the table
    workspace_radius: float = 5.0  # any coordinate beyond this (m) is not a rope on a table
    delta_slack: float = 1e-6  # float32 round-off allowed on the delta bounds

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> ActionRules:
        d = dict(d or {})
        known = {k: d[k] for k in cls().__dict__ if k in d}
        return cls(**known)

    @classmethod
    def permissive(cls) -> ActionRules:
        """Rules for real data, where deltas are whatever the robot did."""
        return cls(delta_min=0.0, delta_max=1.0, min_bimanual_gap=0, spacing_tolerance=0.5)


@dataclass
class EpisodeRecord:
    """One whole episode, as producers yield it and the writer takes it."""

    episode_id: int
    states: np.ndarray  # (T+1, 70, 3) float32, metres
    active: np.ndarray  # (T, 2) bool
    index: np.ndarray  # (T, 2) int16
    delta: np.ndarray  # (T, 2, 2) float32, metres
    source: str = "sim"
    rope_id: str = "sim"
    recipe_id: str = ""
    timestamps: np.ndarray | None = None  # (T+1,) float64 seconds; default 0, 1, 2, ...
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (T, ...)
    quality: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (T+1,)
    meta: dict[str, Any] = field(default_factory=dict)  # seeds, recording path, ...

    @property
    def n_transitions(self) -> int:
        return int(self.active.shape[0])

    @classmethod
    def from_actions(
        cls,
        episode_id: int,
        states: np.ndarray,
        active: np.ndarray,
        index: np.ndarray,
        delta: np.ndarray,
        **kwargs: Any,
    ) -> EpisodeRecord:
        """Build a record, casting arrays to the stored dtypes and cleaning idle hands."""
        active = np.asarray(active, dtype=bool)
        index = np.where(active, np.asarray(index), 0).astype(np.int16)
        delta = np.where(active[..., None], np.asarray(delta, dtype=np.float32), 0.0)
        return cls(
            episode_id=int(episode_id),
            states=np.asarray(states, dtype=np.float32),
            active=active,
            index=index,
            delta=delta.astype(np.float32),
            **kwargs,
        )

    def timestamps_or_default(self) -> np.ndarray:
        if self.timestamps is None:
            return np.arange(self.states.shape[0], dtype=np.float64)
        return np.asarray(self.timestamps, dtype=np.float64)
