"""Errors of remote dataset access; each names the URL (and the cached file) it is about."""

from __future__ import annotations

from dlo_data.errors import DloDataError


class RemoteError(DloDataError):
    """A remote dataset could not be reached, listed or fetched."""


class DownloadError(RemoteError):
    """A shard or manifest download kept failing after every retry."""


class ChecksumMismatchError(DownloadError):
    """Downloaded bytes differ from the manifest's sha256 or size (never used)."""


class RemoteNotFoundError(DownloadError):
    """The server has no such file (HTTP 404 or a missing object): retrying cannot help."""

    def __init__(self, url: str, hint: str = "") -> None:
        super().__init__(f"not found: {url}{f' ({hint})' if hint else ''}")
        self.file = url
