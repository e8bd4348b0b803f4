"""Errors of remote dataset access; each names the URL (and the cached file) it is about."""

from __future__ import annotations

from dlo_data.errors import DloDataError


class RemoteError(DloDataError):
    """A remote dataset could not be reached, listed or fetched."""


class DownloadError(RemoteError):
    """A shard or manifest download kept failing after every retry."""


class ChecksumMismatchError(DownloadError):
    """Downloaded bytes differ from the manifest's sha256 or size (never used)."""
