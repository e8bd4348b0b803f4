"""A record of the releases this installation verified in full, keyed by their exact bytes.

`verify` is a pure function of a release's files and of the code that checks them. So when
every file of a folder has, byte for byte (sha256), the content of a folder that this same
code verified in full and found good, the deep checks (every rule on every row, MCAP
agreement, statistics, card) would give the same answer again: `verify` then hashes every file,
finds the record and reports it instead of re-reading every row. `release` verifies every
release in full before publishing it, so a `verify` straight after a `release` costs one hash
pass. What keeps this honest:

- the key is the sha256 of the list of every file of the folder (but `.cache/`, which no
  check reads) with the sha256 of its content, plus a digest of the checking code (every
  module of the installed `dlo_data` and its shipped schemas, recipes and cards) and the
  versions of Python, numpy, pyarrow and mcap, plus whether MCAP was checked. A changed,
  added, removed or renamed file, or other code, gives another key: the deep checks run;
- only passing verifications are recorded, with the warnings they gave (they are repeated);
- the record lives outside the release, in this user's cache folder
  (`$DLO_DATA_CACHE/verified`, else `~/.cache/dlo-data/verified`): a release cannot bring
  its own record, so a downloaded or edited release is always checked in full the first
  time. Whoever can write that folder can forge a record, as whoever can write the installed
  code can change the checks; `verify --full` ignores records.

Records are small JSON files; the newest `KEEP` are kept.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import platform
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

from dlo_data.errors import DloDataError
from dlo_data.store.atomic import write_bytes_atomic
from dlo_data.store.jsonread import read_json

KEEP = 256
FORMAT = 1


def cache_dir() -> Path:
    """`$DLO_DATA_CACHE/verified`, else `$XDG_CACHE_HOME/dlo-data/verified`, else
    `~/.cache/dlo-data/verified` (beside the column caches and remote mirrors)."""
    env = os.environ.get("DLO_DATA_CACHE")
    if env:
        return Path(env) / "verified"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dlo-data" / "verified"


@lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 over every module of the installed `dlo_data` and its shipped resource files,
    with the versions of the libraries the checks decode with."""
    import numpy
    import pyarrow

    from dlo_data import __version__
    from dlo_data.resources import RESOURCE_FOLDERS, resource_dir

    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parents[1]
    files = [(f"dlo_data/{p.relative_to(pkg).as_posix()}", p) for p in sorted(pkg.rglob("*.py"))]
    for name in RESOURCE_FOLDERS:
        try:
            top = resource_dir(name)
        except FileNotFoundError:
            continue
        files += [(f"{name}/{p.relative_to(top).as_posix()}", p)
                  for p in sorted(top.rglob("*")) if p.is_file()]
    for rel, p in files:
        h.update(rel.encode() + b"\0" + p.read_bytes() + b"\0")
    try:
        from importlib.metadata import version

        mcap_version = version("mcap")
    except Exception:
        mcap_version = "?"
    h.update(json.dumps([__version__, platform.python_version(), numpy.__version__,
                         pyarrow.__version__, mcap_version]).encode())
    return h.hexdigest()


def content_key(digests: Mapping[str, str], check_mcap: bool) -> str:
    """The key of one folder's content (relative path -> sha256 of every file) as checked."""
    doc = json.dumps({"format": FORMAT, "code": code_digest(), "check_mcap": bool(check_mcap),
                      "files": sorted(digests.items())}, separators=(",", ":"))
    return hashlib.sha256(doc.encode()).hexdigest()


def lookup(key: str) -> dict[str, Any] | None:
    """The record of a passing full verification under `key`, or None."""
    path = cache_dir() / f"{key}.json"
    try:
        doc = read_json(path, what="verify record")
    except DloDataError:  # unreadable, damaged, nested too deep: no record
        return None
    if not isinstance(doc, dict) or doc.get("key") != key or doc.get("ok") is not True:
        return None
    return doc


def record(key: str, *, checked: Mapping[str, Any], warnings: list[str], check_mcap: bool
           ) -> None:
    """Remember a passing full verification (best effort: an unwritable cache is skipped)."""
    from dlo_data import __version__

    folder = cache_dir()
    doc = {"key": key, "ok": True, "check_mcap": check_mcap, "tool": f"dlo-data {__version__}",
           "verified_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           "checked": dict(checked), "warnings": list(warnings)}
    try:
        folder.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(folder / f"{key}.json", json.dumps(doc).encode())
        _prune(folder)
    except OSError:
        return


def _prune(folder: Path) -> None:
    found = []
    for p in folder.glob("*.json"):
        try:
            found.append((p.stat().st_mtime, p))
        except OSError:
            continue
    for _, p in sorted(found, reverse=True)[KEEP:]:
        p.unlink(missing_ok=True)
