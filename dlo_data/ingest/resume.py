"""What `dlo-data ingest --resume` skips: recordings whose episodes a manifest already commits.

A recording is named by its `recording_id` (path relative to SRC, plus the LeRobot episode) and
fingerprinted by its files' relative paths, sizes and modification times (`recording_key`):
cheap to compute (no file is read) and changed by any rewrite. Both are stored in every episode's
meta, and the pipeline commits only at recording boundaries, so a recording is either wholly in the
manifest or not at all. A recording that gave no episode (skipped as bad, or every frame rejected)
is remembered through its `skipped_recording` / `empty_recording` event, so a resume does not count
it twice.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dlo_data.ingest.base import Recording

NO_EPISODE_EVENTS = ("skipped_recording", "empty_recording")


def recording_files(recording: Recording, pattern: str | None = None) -> list[Path]:
    """The files a recording is read from: the file itself, or the files under its folder
    (only those matching `pattern` directly inside it, for layouts whose sub-folders are other
    recordings)."""
    p = recording.path
    if p.is_file():
        return [p]
    found = p.glob(pattern) if pattern else p.rglob("*")
    return sorted(f for f in found if f.is_file())


def fingerprint(root: Path, files: list[Path]) -> str:
    """blake2b of (relative path, size, mtime_ns) of each file: no content is read."""
    h = hashlib.blake2b(digest_size=12)
    for f in files:
        st = f.stat()
        rel = f.name if f == root else str(f.relative_to(root))
        h.update(f"{rel}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


@dataclass
class CommittedRecordings:
    """recording_id -> recording_key of everything a manifest already holds."""

    keys: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_manifest(cls, manifest: Any) -> CommittedRecordings:
        out = cls()
        committed = {str(e) for e in manifest.episodes.id}
        for eid, meta in manifest.episode_meta.items():
            if eid in committed and isinstance(meta, dict) and "recording" in meta:
                out.keys[str(meta["recording"])] = str(meta.get("recording_key", ""))
        for name in NO_EPISODE_EVENTS:
            for d in (manifest.events.get(name) or {}).get("details", []):
                if isinstance(d, dict) and "recording" in d:
                    out.keys.setdefault(str(d["recording"]), str(d.get("recording_key", "")))
        return out

    def status(self, recording_id: str, key: str) -> str:
        """'new', 'done' (same files as when committed) or 'changed' (files rewritten since)."""
        if recording_id not in self.keys:
            return "new"
        return "done" if self.keys[recording_id] == key else "changed"
