"""The one rule for which file paths a dataset may name: shared by the client and the server.

A manifest is data from elsewhere (a download, a served folder someone else writes), so the
paths it names are checked before anything is fetched, joined or handed out. A dataset's files
are relative POSIX paths under `data/` (Parquet) or `mcap/` (MCAP), sub-folders allowed, as a
plain dataset (`data/shard-00000.parquet`) and a release (`data/sim/train-00000-of-00001.parquet`)
write them. Refused: absolute paths, `..` or `.` parts, empty parts (`data//x`), backslashes,
drive letters or any `:`, hidden parts (`.x`), characters outside `[A-Za-z0-9._=+-]`, and a
`data/` file that is not `.parquet` or an `mcap/` file that is not `.mcap`.

The server (`dlo_data.serve.catalog`) applies this same rule and adds the check only it can
make: the real path, symlinks resolved, lies inside the dataset folder.
"""

from __future__ import annotations

import re

from dlo_data.errors import DatasetCorruptError

# folder -> the only file suffix it may hold
DATASET_DIRS = {"data": ".parquet", "mcap": ".mcap"}
MAX_DEPTH = 8  # data/<config>/<split>/... deeper than this is not a layout dlo-data writes
_PART = re.compile(r"^[A-Za-z0-9_=+-][A-Za-z0-9._=+-]*$")


def path_problem(rel: object) -> str | None:
    """Why `rel` may not be a dataset file path, or None when it may."""
    if not isinstance(rel, str) or not rel:
        return "not a non-empty string"
    if "\\" in rel or ":" in rel:
        return "backslashes, drive letters and ':' are not allowed"
    if rel.startswith("/"):
        return "absolute paths are not allowed"
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        return "empty, '.' and '..' parts are not allowed"
    if len(parts) < 2 or parts[0] not in DATASET_DIRS:
        return "a dataset file lies under data/ or mcap/"
    if len(parts) > MAX_DEPTH:
        return f"more than {MAX_DEPTH} levels deep"
    bad = next((p for p in parts if not _PART.match(p)), None)
    if bad is not None:
        return f"part {bad!r} has characters outside [A-Za-z0-9._=+-] or starts with '.'"
    suffix = DATASET_DIRS[parts[0]]
    if not parts[-1].endswith(suffix):
        return f"files under {parts[0]}/ end in {suffix}"
    return None


def is_safe_dataset_path(rel: object) -> bool:
    return path_problem(rel) is None


def check_dataset_path(rel: object, *, file: str | None = None) -> str:
    """`rel` itself when it is a safe dataset file path; `DatasetCorruptError` otherwise."""
    problem = path_problem(rel)
    if problem is not None:
        raise DatasetCorruptError(f"manifest names an unsafe shard path {rel!r} ({problem})",
                                  file=file)
    assert isinstance(rel, str)
    return rel
