"""The ingest stage's user-facing error.

An `IngestError` names the recording file and, when known, the frame (camera frame or tuple)
and what is wrong, so `dlo-data ingest` can report a bad recording in one line and skip it.
"""

from __future__ import annotations

from dlo_data.errors import DloDataError


class IngestError(DloDataError):
    """A recording (or a frame of it) that cannot become episode records."""

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        frame: int | None = None,
        reason: str = "bad_recording",
    ) -> None:
        super().__init__(message, file=file, step=frame)
        self.frame = frame
        self.kind = reason  # short machine-readable reason for the summary table
        where = [str(file)] if file is not None else []
        if frame is not None:
            where.append(f"frame {frame}")
        self.args = (f"{', '.join(where)}: {message}" if where else message,)

    def __str__(self) -> str:
        return str(self.args[0])
