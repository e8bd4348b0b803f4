"""`checksums.sha256`: one `sha256sum`-compatible line per file of a release.

`sha256sum -c checksums.sha256` checks a downloaded release without dlo-data installed.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from dlo_data.errors import DloDataError
from dlo_data.release.layout import CHECKSUMS
from dlo_data.store.atomic import sha256_file, write_bytes_atomic
from dlo_data.store.layout import TMP_PREFIX

# `upload_large_folder` keeps its resumable upload state here; it is not part of the release.
UPLOAD_CACHE = ".cache/"


def release_files(root: Path) -> list[str]:
    """Every file of the release but the checksum list itself, sorted, as posix paths."""
    out = []
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith(UPLOAD_CACHE) or p.name.startswith(TMP_PREFIX):
            continue
        if p.is_file() and rel != CHECKSUMS:
            out.append(rel)
    return out


def write_checksums(root: Path, known: Mapping[str, str] | None = None) -> dict[str, str]:
    """Write the list; `known` holds digests of files just written and hashed by their writer
    (the shards: `store.shard_sink` hashes each committed file), the rest are hashed here."""
    known = known or {}
    sums = {rel: known.get(rel) or sha256_file(root / rel) for rel in release_files(root)}
    text = "".join(f"{h}  {rel}\n" for rel, h in sums.items())
    write_bytes_atomic(root / CHECKSUMS, text.encode())
    return sums


def read_checksums(root: Path) -> dict[str, str]:
    path = root / CHECKSUMS
    if not path.exists():
        raise DloDataError(f"no {CHECKSUMS}: not a dlo-data release", file=str(root))
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DloDataError(f"not UTF-8 text ({exc.reason} at byte {exc.start})",
                           file=str(path)) from None
    sums: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        h, sep, rel = line.partition("  ")
        if not sep or len(h) != 64:
            raise DloDataError(f"line {n} is not '<sha256>  <path>'", file=str(path))
        sums[rel] = h
    return sums


def checksum_problems(root: Path, digests: Mapping[str, str] | None = None) -> list[str]:
    """Files missing, unlisted or whose content changed, one message each (empty when intact).
    `digests` holds the sha256 of files just hashed by the caller (not hashed again)."""
    digests = digests or {}
    listed = read_checksums(root)
    present = set(release_files(root))
    missing = sorted(set(listed) - present)
    problems = [f"{rel}: listed in {CHECKSUMS} but missing" for rel in missing]
    problems += [f"{rel}: file not listed in {CHECKSUMS}" for rel in sorted(present - set(listed))]
    for rel in sorted(present & set(listed)):
        if (digests.get(rel) or sha256_file(root / rel)) != listed[rel]:
            problems.append(f"{rel}: sha256 differs from {CHECKSUMS} (modified or corrupted)")
    return problems
