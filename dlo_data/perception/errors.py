"""The perception stage's user-facing error.

A `PerceptionError` names the file (colour image, depth image, camera.json or profile) and, when the
caller knows it, the episode and frame, plus what is wrong, so ingest can report and skip a frame.
"""

from __future__ import annotations

from dlo_data.errors import DloDataError


class PerceptionError(DloDataError):
    """A frame, camera model or backend that perception cannot turn into a rope state."""

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        episode: int | None = None,
        frame: int | None = None,
    ) -> None:
        super().__init__(message, file=file, episode=episode, step=frame)
        self.frame = frame
        if frame is not None:  # camera frames are "frame N", not the store's "step N"
            where = [str(w) for w in (file,) if w is not None]
            if episode is not None:
                where.append(f"episode {episode}")
            where.append(f"frame {frame}")
            self.args = (f"{', '.join(where)}: {message}",)

    def __str__(self) -> str:
        return str(self.args[0])
