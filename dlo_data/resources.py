"""Locate the non-Python folders (schemas/, generators/, perception/, cards/).

In a wheel they are shipped under `dlo_data/_data/`; in an editable install or a source checkout
they sit at the repository root next to `dlo_data/`. Both are searched, wheel first.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent
RESOURCE_FOLDERS = ("schemas", "generators", "perception", "cards")


def resource_dir(name: str) -> Path:
    """Path of one shipped folder, e.g. `resource_dir("generators")`."""
    if name not in RESOURCE_FOLDERS:
        raise ValueError(f"unknown resource folder {name!r}; expected one of {RESOURCE_FOLDERS}")
    for candidate in (_PACKAGE_DIR / "_data" / name, _PACKAGE_DIR.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        f"dlo-data resource folder {name!r} not found next to {_PACKAGE_DIR}; "
        "the installation is incomplete (reinstall the package)"
    )


def resource_file(folder: str, name: str) -> Path:
    """Path of one file in a shipped folder; a bare name gets its folder's default suffix."""
    directory = resource_dir(folder)
    path = directory / name
    if not path.suffix:
        path = path.with_suffix(".json" if folder == "schemas" else ".toml")
    return path
