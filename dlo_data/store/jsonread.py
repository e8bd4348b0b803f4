"""JSON files read with a size and a depth bound: one error line, never a RecursionError.

A 100,000-deep nested `manifest.json` crashed `validate`, `info`, `open_dataset` and resumed
writers with RecursionError (raised by the JSON parser, or later by code walking the parsed
document, `json.dumps` on save among it). Every manifest and JSON side file is read here: at
most `max_bytes` (a file claiming more is refused before it is read), parsed with the parser's
own recursion failure caught, then walked without recursion to refuse anything nested deeper
than `max_depth` (no dlo-data document comes near it: a manifest is 5 deep, a stats block 6).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from dlo_data.errors import DatasetCorruptError

MAX_DEPTH = 64
MANIFEST_MAX_BYTES = 1 << 30  # a paper-sized manifest (2.42 M transitions) is ~20 MB
SIDE_FILE_MAX_BYTES = 64 << 20  # stats.json, info.json, a verify record


def depth_over(doc: Any, limit: int = MAX_DEPTH) -> bool:
    """True when containers in `doc` nest deeper than `limit` (walked with a stack)."""
    stack: list[tuple[Any, int]] = [(doc, 1)]
    while stack:
        value, depth = stack.pop()
        if depth > limit:
            return True
        if isinstance(value, dict):
            stack.extend((v, depth + 1) for v in value.values() if isinstance(v, (dict, list)))
        elif isinstance(value, list):
            stack.extend((v, depth + 1) for v in value if isinstance(v, (dict, list)))
    return False


def loads_bounded(raw: bytes | str, *, file: str, what: str = "file",
                  max_depth: int = MAX_DEPTH) -> Any:
    """`json.loads(raw)`, every failure one `DatasetCorruptError` naming `file`. Bytes must be
    UTF-8 (as RFC 8259 says; json.loads would guess UTF-16 from a stray BOM)."""
    try:
        doc = json.loads(raw.decode("utf-8") if isinstance(raw, bytes) else raw)
    except RecursionError:
        raise DatasetCorruptError(f"{what} is nested too deeply to read (more than "
                                  f"{max_depth} levels)", file=file) from None
    except UnicodeDecodeError as exc:
        raise DatasetCorruptError(f"{what} is not UTF-8 text ({exc.reason} at byte "
                                  f"{exc.start})", file=file) from None
    except ValueError as exc:
        raise DatasetCorruptError(f"{what} is not valid JSON ({exc})", file=file) from None
    if depth_over(doc, max_depth):
        raise DatasetCorruptError(f"{what} is nested more than {max_depth} levels deep",
                                  file=file)
    return doc


def read_json(path: Path, *, what: str = "file", max_bytes: int = SIDE_FILE_MAX_BYTES,
              max_depth: int = MAX_DEPTH) -> Any:
    """The JSON document in `path`, bounded (module doc); OSError is one line too."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > max_bytes:
                raise DatasetCorruptError(f"{what} is {size:,} B, more than the {max_bytes:,} B "
                                          "a dlo-data file may hold", file=str(path))
            raw = f.read(max_bytes + 1)
    except IsADirectoryError:
        raise DatasetCorruptError(f"{what} is a folder, not a file", file=str(path)) from None
    except OSError as exc:
        raise DatasetCorruptError(f"cannot read the {what} ({exc.strerror or exc})",
                                  file=str(path)) from exc
    if len(raw) > max_bytes:  # grew while read, or a special file
        raise DatasetCorruptError(f"{what} is more than the {max_bytes:,} B a dlo-data file "
                                  "may hold", file=str(path))
    return loads_bounded(raw, file=str(path), what=what, max_depth=max_depth)
