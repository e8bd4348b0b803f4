"""The `release` section of a release manifest, read by the card, `verify` and the HF loader.

Its own module so that those readers need not import the builder (which imports them).
"""

from __future__ import annotations

from typing import Any

from dlo_data.errors import DloDataError
from dlo_data.store.manifest import Manifest
from dlo_data.store.provenance import ReleaseInfo, ReleaseSource


def release_info(manifest: Manifest, *, file: str | None = None) -> ReleaseInfo:
    """The typed `release` section of a release manifest, or a clear error for a dataset."""
    p = manifest.provenance
    if not isinstance(p, ReleaseSource) or p.release is None:
        raise DloDataError("not a dlo-data release (manifest source.kind is not 'release'); "
                           "build one with dlo-data release", file=file)
    return p.release


def release_block(manifest: Manifest, *, file: str | None = None) -> dict[str, Any]:
    """The `release` section as the JSON dict it is stored as (see `release_info`)."""
    return release_info(manifest, file=file).raw

