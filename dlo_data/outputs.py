"""Where a command may write: checked before any input is read or anything is created."""

from __future__ import annotations

from pathlib import Path

from dlo_data.errors import DloDataError


def check_output_folder(out: str | Path, flag: str = "--out") -> None:
    """Refuse an output folder that is a file or lies under one (no traceback, nothing made)."""
    out = Path(out)
    for p in (out, *out.parents):
        if p.exists():
            if not p.is_dir():
                raise DloDataError(f"{flag} {out}: {p} is a file, not a folder")
            return
