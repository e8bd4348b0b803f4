"""Which datasets a server exposes, and the only files it will ever hand out.

Served folders are scanned (symlinks not followed) for dataset folders (those holding
`manifest.json`). A dataset id is the served folder's name plus the relative path, e.g.
`lab/sim/quick`. A file request is answered only when its path is exactly `manifest.json` or a
shard path named in that dataset's manifest *and* the real path (symlinks resolved) lies inside
that dataset's folder: `..`, encoded traversal and symlinks out of the folder match nothing.

Manifest paths follow the client's rule (`dlo_data.remote.paths`, one function for both sides):
a manifest naming `../secret.txt` or any path outside `data/` and `mcap/` gets the whole
dataset refused (403, the path named), and so does a shard that is a symlink leading out of the
dataset folder. A stray file in a dataset folder is reported as a warning (in the dataset's
summary and once in the log, by name), never a reason to refuse its episodes.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from dlo_data.errors import DatasetCorruptError, DloDataError
from dlo_data.opener import open_dataset
from dlo_data.remote.paths import path_problem
from dlo_data.store.integrity import Violation, file_violations, footer_violations
from dlo_data.store.layout import MANIFEST
from dlo_data.store.manifest import Manifest, load_manifest
from dlo_data.store.reader import Dataset

_SKIP_DIRS = {"data", "mcap", "meta", "figures", "__pycache__", "node_modules"}
log = logging.getLogger(__name__)


class NotFound(DloDataError):
    """Nothing servable at this dataset id or path (also the answer to every traversal)."""


class Refused(DloDataError):
    """The manifest names a file the server will not hand out (unsafe path, symlink out)."""


@dataclass(frozen=True)
class ServedDataset:
    """One dataset folder under one served root."""

    id: str
    path: Path  # resolved dataset folder
    root: Path  # resolved served folder it was found under


def _inside(path: Path, root: Path) -> bool:
    try:
        path.relative_to(root)
    except ValueError:
        return False
    return True


class Catalog:
    """Datasets under the served folders (rescanned at most every `rescan_s`), opened lazily."""

    def __init__(self, roots: list[Path], *, max_depth: int = 4, rescan_s: float = 5.0,
                 max_open: int = 8) -> None:
        self.roots: list[tuple[str, Path]] = []
        names: set[str] = set()
        for r in roots:
            real = Path(r).expanduser().resolve()
            if not real.is_dir():
                raise DloDataError("served path is not a folder", file=str(r))
            name, k = real.name or "root", 2
            while name in names:
                name, k = f"{real.name}-{k}", k + 1
            names.add(name)
            self.roots.append((name, real))
        self.max_depth = max_depth
        self.rescan_s = rescan_s
        self.max_open = max_open
        self._lock = threading.Lock()
        self._scanned_at = -1e9
        self._datasets: dict[str, ServedDataset] = {}
        self._manifests: dict[str, tuple[tuple[int, int], Manifest, frozenset[int]]] = {}
        self._open: OrderedDict[str, tuple[tuple[int, int], Dataset, threading.Lock]] = (
            OrderedDict())
        self._warned: set[tuple[str, str]] = set()

    # -- discovery --------------------------------------------------------------------------
    def _scan(self) -> dict[str, ServedDataset]:
        found: dict[str, ServedDataset] = {}
        for name, root in self.roots:
            for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
                here = Path(dirpath)
                depth = len(here.relative_to(root).parts)
                if MANIFEST in filenames and not (here / MANIFEST).is_symlink():
                    rel = here.relative_to(root).as_posix()
                    ds_id = name if rel == "." else f"{name}/{rel}"
                    found[ds_id] = ServedDataset(ds_id, here, root)
                    dirnames[:] = []  # a dataset's own folders hold no datasets
                    continue
                dirnames[:] = sorted(d for d in dirnames if not d.startswith(".")
                                     and d not in _SKIP_DIRS and depth < self.max_depth)
        return found

    def datasets(self) -> list[ServedDataset]:
        with self._lock:
            if time.monotonic() - self._scanned_at > self.rescan_s:
                self._datasets = self._scan()
                self._scanned_at = time.monotonic()
            return [self._datasets[k] for k in sorted(self._datasets)]

    def split(self, rest: str) -> tuple[ServedDataset, str]:
        """'<dataset id>/<remainder>' -> (dataset, remainder), longest id first."""
        by_id = {d.id: d for d in self.datasets()}
        parts = rest.strip("/").split("/")
        for n in range(len(parts), 0, -1):
            ds = by_id.get("/".join(parts[:n]))
            if ds is not None:
                return ds, "/".join(parts[n:])
        raise NotFound(f"no dataset {rest.strip('/')!r} is served here")

    def get(self, ds_id: str) -> ServedDataset:
        ds, remainder = self.split(ds_id)
        if remainder:
            raise NotFound(f"no dataset {ds_id!r} is served here")
        return ds

    # -- reading ----------------------------------------------------------------------------
    def manifest(self, ds: ServedDataset) -> Manifest:
        """The dataset's manifest, parsed once per version of the file."""
        return self._manifest_entry(ds)[1]

    def episode_ids(self, ds: ServedDataset) -> frozenset[int]:
        return self._manifest_entry(ds)[2]

    def _manifest_entry(self, ds: ServedDataset) -> tuple[tuple[int, int], Manifest,
                                                          frozenset[int]]:
        try:
            st = (ds.path / MANIFEST).stat()
        except OSError:
            raise NotFound(f"dataset {ds.id} is gone") from None
        stamp = (st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._manifests.get(ds.id)
        if hit is not None and hit[0] == stamp:
            return hit
        m = load_manifest(ds.path)
        for shard in m.shards:
            for e in (shard.parquet, shard.mcap):
                problem = None if e is None else path_problem(e.path)
                if problem is not None:
                    assert e is not None
                    raise Refused(f"manifest names an unsafe shard path {e.path!r} ({problem}); "
                                  "nothing of this dataset is served", file=f"{ds.id}/{MANIFEST}")
        entry = (stamp, m, frozenset(int(e) for e in m.episodes.id))
        with self._lock:
            self._manifests[ds.id] = entry
        return entry

    def open(self, ds: ServedDataset) -> tuple[Dataset, threading.Lock]:
        """The opened dataset (reopened when its manifest changed) and a lock for decoding."""
        st = (ds.path / MANIFEST).stat()
        stamp = (st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._open.get(ds.id)
            if hit is not None and hit[0] == stamp:
                self._open.move_to_end(ds.id)
                return hit[1], hit[2]
        self.check(ds)
        # one row group decoded per episode request, a few kept: memory stays bounded however
        # many datasets are served; check() did the "fast" checks
        opened = open_dataset(ds.path, verify="none", fetch="row_group")
        with self._lock:
            entry = (stamp, opened, threading.Lock())
            self._open[ds.id] = entry
            self._open.move_to_end(ds.id)
            while len(self._open) > self.max_open:
                self._open.popitem(last=False)
            return entry[1], entry[2]

    def check(self, ds: ServedDataset) -> list[str]:
        """The "fast" checks of `open_dataset`, server style: warnings returned, errors raised.

        Every shard must be a file inside the dataset folder with its recorded size and a
        readable footer; a file the manifest does not name is only a warning (named), so one
        stray `notes.txt` does not take the dataset's episodes offline.
        """
        m = self.manifest(ds)
        for shard in m.shards:
            for e in (shard.parquet, shard.mcap):
                if e is not None:
                    self._inside_dataset(ds, e.path)
        errors, warnings = self._violations(ds, m, footers=True)
        if errors:
            v = errors[0]
            raise DatasetCorruptError(v.message, file=f"{ds.id}/{v.file}" if v.file else ds.id)
        return warnings

    def warnings(self, ds: ServedDataset) -> list[str]:
        """Stray and leftover files of `ds`, named (cheap: a listing, no footers read)."""
        return self._violations(ds, self.manifest(ds), footers=False)[1]

    def _violations(self, ds: ServedDataset, m: Manifest, *,
                    footers: bool) -> tuple[list[Violation], list[str]]:
        found = list(file_violations(ds.path, m, hash_files=False))
        if footers:
            found += footer_violations(ds.path, m)
        errors = [v for v in found if v.severity == "error" and v.rule != "file_extra"]
        warnings = [f"{v.file}: {v.message} (ignored)" if v.file else v.message
                    for v in found if v not in errors]
        with self._lock:
            new = [w for w in warnings if (ds.id, w) not in self._warned]
            self._warned.update((ds.id, w) for w in new)
        for w in new:
            log.warning("%s: %s", ds.id, w)
        return errors, warnings

    def warn_once(self, ds_id: str, message: str) -> None:
        """Log `message` about a dataset once per server (a listing is asked for often)."""
        with self._lock:
            if (ds_id, message) in self._warned:
                return
            self._warned.add((ds_id, message))
        log.warning("%s: %s", ds_id, message)

    def public(self, file: str | None) -> str | None:
        """A served file as the client knows it (`<root name>/...`), never the server's path."""
        if file is None or not Path(file).is_absolute():
            return file
        for name, root in self.roots:
            try:
                return f"{name}/{Path(file).resolve().relative_to(root).as_posix()}"
            except (ValueError, OSError):
                continue
        return file

    def _inside_dataset(self, ds: ServedDataset, rel: str) -> Path:
        real = (ds.path / rel).resolve()
        if not _inside(real, ds.path):
            raise Refused(f"{rel} leads out of the dataset folder (a symlink?); refused",
                          file=ds.id)
        return real

    def file(self, ds: ServedDataset, rel: str) -> Path:
        """The real path of an allowed file of `ds`; `NotFound` / `Refused` for anything else."""
        allowed = {MANIFEST}
        m = self.manifest(ds)  # refuses a dataset whose manifest names an unsafe path
        if rel != MANIFEST:
            for s in m.shards:
                allowed.add(s.parquet.path)
                if s.mcap is not None:
                    allowed.add(s.mcap.path)
        if rel not in allowed:
            raise NotFound(f"{ds.id}/{rel} is not a file of this dataset")
        real = self._inside_dataset(ds, rel)
        if not real.is_file():
            raise NotFound(f"{ds.id}/{rel} is not a file of this dataset")
        return real
