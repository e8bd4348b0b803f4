"""What every reader shares: the recording handle, the per-run context and the rejection log.

A reader module (one per layout) exposes `FORMAT`, `DESCRIPTION`, `detect(src)`,
`discover(src) -> list[Recording]` and `read(recording, ctx) -> Iterator[EpisodeRecord]`.
Readers stream: they yield each episode as soon as it is closed and keep no frames around.
Episode ids they yield are local (0, 1, ...); the pipeline renumbers them across recordings.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.rope_action import ActionLimits
from dlo_data.ingest.rope_geometry import RopeGeometry
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.records import ActionRules

if TYPE_CHECKING:
    from dlo_data.ingest.perceive_frames import FramePerceiver


@dataclass(frozen=True)
class Recording:
    """One unit of input that becomes zero or more episodes: a folder or a file."""

    path: Path
    format: str
    recording_id: str  # path relative to SRC: stored as the episodes' recipe_id
    part: int | None = None  # one episode of a multi-episode file (LeRobot episode index)

    def __str__(self) -> str:
        return str(self.path)


@dataclass(frozen=True)
class Rejection:
    """A frame, tuple or transition left out of the dataset, and why."""

    reason: str  # short key for the summary table, e.g. "far_target", "perception_fail"
    file: str
    frame: int | None
    message: str

    def __str__(self) -> str:
        where = self.file if self.frame is None else f"{self.file}, frame {self.frame}"
        return f"{where}: {self.message}"


@dataclass
class IngestContext:
    """Options of one run plus what a reader reports while reading one recording."""

    perception: str = "default"  # perception profile name or path
    rope: str | None = None  # --rope: overrides whatever the recording says
    strict: bool = False
    profile: RopeProfile = field(default_factory=RopeProfile)  # units, resampling, hook, rules
    frames_read: int = 0
    warned: Counter[str] = field(default_factory=Counter)  # kept frames perception marked warn
    rejections: list[Rejection] = field(default_factory=list)
    _perceiver: Any = None

    @property
    def geometry(self) -> RopeGeometry:
        """Recorded states and actions -> metres, 70 points, the table at z = 0."""
        return RopeGeometry(self.profile)

    @property
    def rules(self) -> ActionRules:
        """The dataset's rules, which readers check every state against as they read it."""
        return self.profile.rules()

    @property
    def limits(self) -> ActionLimits:
        """The action bounds steps are dropped by (the profile's, else the defaults)."""
        return self.profile.limits()

    @property
    def action_hook(self) -> str | None:
        return self.profile.action_hook

    @property
    def perceiver(self) -> FramePerceiver:
        """The perception adapter, built on first use: tuple folders never load perception."""
        if self._perceiver is None:
            from dlo_data.ingest.perceive_frames import FramePerceiver

            self._perceiver = FramePerceiver(self.perception)
        return self._perceiver

    def reject(self, reason: str, message: str, *, file: str | Path, frame: int | None) -> None:
        """Log a dropped frame/tuple; under --strict it stops the run instead."""
        if self.strict:
            raise IngestError(message, file=str(file), frame=frame, reason=reason)
        self.rejections.append(Rejection(reason, str(file), frame, message))

    def rope_id(self, recorded: str | None = None) -> str:
        return self.rope or self.profile.name or (recorded or "unknown")

    def rejected_by_reason(self) -> Counter[str]:
        return Counter(r.reason for r in self.rejections)
