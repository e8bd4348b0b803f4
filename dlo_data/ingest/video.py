"""Forward-only frame access to a video file by time stamp, through PyAV when it is installed.

LeRobot v3 stores each camera as MP4 files holding many episodes back to back; a row's frame is
at `from_timestamp + timestamp` of its file. Ingest asks for increasing times, so one decoder
runs forward through the file and holds a single frame: memory stays bounded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.limits import check_regular


def _av() -> Any:
    try:
        import av
    except ImportError:
        raise IngestError(
            "this colour feature is stored as video; decoding it needs PyAV: pip install av "
            "(or re-export the dataset with image features)", reason="missing_dependency",
        ) from None
    return av


class VideoFrames:
    """Frames of one video file at increasing times (seconds)."""

    def __init__(self, path: Path, fps: float) -> None:
        av = _av()
        self.path = path
        self.tolerance = 0.5 / fps
        try:
            check_regular(path)  # not a FIFO or device named like a video
        except FileNotFoundError:
            raise IngestError("no such video file", file=str(path), reason="unreadable") from None
        try:
            self._container = av.open(str(path))
            self._stream = self._container.streams.video[0]
            self._frames = self._container.decode(self._stream)
        except (OSError, av.error.FFmpegError, IndexError) as e:
            raise IngestError(f"cannot open video: {e}", file=str(path),
                              reason="unreadable") from None
        self._last: Any = None

    def at(self, t: float, *, frame: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the frame shown at time t; times must not decrease."""
        while self._last is None or self._last.time < t - self.tolerance:
            try:
                self._last = next(self._frames)
            except StopIteration:
                raise IngestError(f"video ends before t = {t:.3f} s", file=str(self.path),
                                  frame=frame, reason="count_mismatch") from None
            except Exception as e:  # PyAV raises its own decode errors
                raise IngestError(f"corrupt video: {e}", file=str(self.path), frame=frame,
                                  reason="corrupt_image") from None
        if abs(self._last.time - t) > self.tolerance:
            raise IngestError(f"no video frame at t = {t:.3f} s (nearest {self._last.time:.3f} s)",
                              file=str(self.path), frame=frame, reason="count_mismatch")
        return self._last.to_ndarray(format="rgb24")

    def close(self) -> None:
        self._container.close()
