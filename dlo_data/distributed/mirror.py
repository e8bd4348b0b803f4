"""Mirror a local dataset folder to any fsspec URL (s3://, gs://, file://, ...), manifest last.

The driver writes and commits locally (fsync + rename semantics need a real file system), then
uploads new shard files and finally the manifest, so a reader of the URL never sees a manifest
naming a shard that is not there yet.
"""

from __future__ import annotations

from pathlib import Path

from dlo_data.errors import DloDataError
from dlo_data.store.layout import MANIFEST, TMP_PREFIX, WRITER_LOCK
from dlo_data.urls import is_url

__all__ = ["FsspecMirror", "is_url"]


class FsspecMirror:
    """Upload what changed in `local` to `url` after every commit."""

    def __init__(self, local: Path, url: str) -> None:
        try:
            import fsspec
        except ImportError as exc:  # pragma: no cover - fsspec ships with datasets
            raise DloDataError("writing to a URL needs fsspec: pip install fsspec") from exc
        self.local = Path(local)
        self.url = url.rstrip("/")
        try:
            self.fs, self.root = fsspec.core.url_to_fs(self.url)
        except (ValueError, ImportError) as exc:
            raise DloDataError(f"cannot open output URL ({exc}); install the fsspec package for "
                               "that protocol (s3fs, gcsfs, ...)", file=url) from exc
        self._uploaded: dict[str, int] = {}

    def pull_manifest(self) -> bool:
        """Fetch the remote manifest into the local folder (for --resume); False if none."""
        remote = f"{self.root}/{MANIFEST}"
        if not self.fs.exists(remote):
            return False
        self.local.mkdir(parents=True, exist_ok=True)
        self.fs.get(remote, str(self.local / MANIFEST))
        for info in self.fs.find(self.root, detail=True).values():
            rel = info["name"][len(self.root.rstrip("/")) + 1 :]
            self._uploaded[rel] = int(info.get("size") or 0)
        return True

    def sync(self) -> int:
        """Upload new or changed files, manifest last; returns the number of files sent."""
        sent = 0
        files = sorted(p for p in self.local.rglob("*") if p.is_file())
        for p in files:
            rel = p.relative_to(self.local).as_posix()
            if rel in (MANIFEST, WRITER_LOCK) or p.name.startswith(TMP_PREFIX):
                continue
            size = p.stat().st_size
            if self._uploaded.get(rel) == size:
                continue
            self.fs.makedirs(f"{self.root}/{Path(rel).parent.as_posix()}", exist_ok=True)
            self.fs.put_file(str(p), f"{self.root}/{rel}")
            self._uploaded[rel] = size
            sent += 1
        manifest = self.local / MANIFEST
        if manifest.exists():
            self.fs.makedirs(self.root, exist_ok=True)
            self.fs.put_file(str(manifest), f"{self.root}/{MANIFEST}")
            sent += 1
        return sent
