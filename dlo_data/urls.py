"""The one test of "is this a URL or a path", shared by every entry point that takes either."""

from __future__ import annotations

import re
from pathlib import Path

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def is_url(path_or_url: str | Path | object) -> bool:
    """True for 'scheme://...' strings (file:// included); False for paths and Path objects."""
    return isinstance(path_or_url, str) and bool(_URL.match(path_or_url))
