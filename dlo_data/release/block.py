"""The `release` section of a release manifest, read by the card, `verify` and the HF loader.

Its own module so that those readers need not import the builder (which imports them).
"""

from __future__ import annotations

from typing import Any

from dlo_data.errors import DloDataError
from dlo_data.store.manifest import Manifest


def release_block(manifest: Manifest, *, file: str | None = None) -> dict[str, Any]:
    """The `release` section of a release manifest, or a clear error for a plain dataset."""
    rel = manifest.source.get("release") if manifest.source.get("kind") == "release" else None
    if not rel:
        raise DloDataError("not a dlo-data release (manifest source.kind is not 'release'); "
                           "build one with dlo-data release", file=file)
    return rel

