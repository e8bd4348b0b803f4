"""The decoded columns of one or several dataset folders, as flat row arrays a loader gathers from.

Parquet shards are zstd-compressed, so they cannot be memory-mapped as numbers. The first open
decodes them once, streaming shard by shard, into a column cache of `.npy` files (states
(R, 70, 3) float32, action (R, 2, 4) float32, meta (R, 3) int64 = episode id, step, folder);
later opens, and every DataLoader worker, memory-map that cache, so workers share the page cache
instead of each holding a decoded copy, and nothing big is ever pickled. The cache key hashes the
manifests' shard checksums and episode index and the shard files' identity (see `_cache_key`).

The cache is bounded: after every build, caches beyond `$DLO_DATA_COLUMN_CACHE_GB` (default
20) are removed, least recently opened first, together with temporaries of crashed builds
(`prune_column_caches`). The cache just opened is never removed.

`storage="memory"` skips the cache and keeps the decoded arrays in RAM (workers decode again).
No torch import here: columns are numpy.

`columns=(...)` adds schema columns beyond those three (a diagnostic such as `settle_time`, or
a column a newer schema adds), each one more `.npy` file laid out from its schema entry alone
(`dlo_data.store.arrow_table.column_layout`: dtype and per-row shape; a null float is NaN), so
a new column reaches the loaders' column arrays with no code here.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import shutil
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dlo_data.errors import DatasetCorruptError, DloDataError
from dlo_data.schema import current_schema
from dlo_data.store.arrow_table import column_layout, column_values
from dlo_data.store.layout import MANIFEST
from dlo_data.store.manifest import Manifest, load_manifest, split_episode_ids
from dlo_data.store.provenance import parse_source
from dlo_data.store.reader import Dataset, open_dataset

CACHE_VERSION = "1"
N_SEG = current_schema().n_segments
Storage = Literal["mmap", "memory"]
PathsLike = str | os.PathLike[str] | Sequence[str | os.PathLike[str]]


def default_cache_dir() -> Path:
    """`$DLO_DATA_CACHE`, else `$XDG_CACHE_HOME/dlo-data`, else `~/.cache/dlo-data`."""
    env = os.environ.get("DLO_DATA_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dlo-data"


COLUMN_CACHE_ENV = "DLO_DATA_COLUMN_CACHE_GB"
DEFAULT_COLUMN_CACHE_GB = 20.0
STALE_TMP_S = 3600.0  # a build temporary untouched this long belongs to a crashed process


def column_cache_limit() -> int:
    """The column cache budget in bytes: `$DLO_DATA_COLUMN_CACHE_GB` (default 20; 0 keeps only
    the cache in use)."""
    from dlo_data.store.sources import env_size_bytes

    return env_size_bytes(COLUMN_CACHE_ENV, DEFAULT_COLUMN_CACHE_GB, "gigabytes")


def _tree_bytes(path: Path) -> int:
    total = 0
    for p in path.rglob("*"):
        try:
            if p.is_file():
                total += p.stat().st_size
        except OSError:
            pass
    return total


def prune_column_caches(
    cache_root: str | os.PathLike[str], *, keep: str | None = None, max_bytes: int | None = None
) -> list[Path]:
    """Remove column caches beyond `max_bytes` (default `column_cache_limit()`), least
    recently opened first, and build temporaries older than an hour; returns what was removed.

    Only folders that are column caches (an `info.json` and a `complete` marker) are counted or
    removed, so other things under the cache root (e.g. `remote/` mirrors) are left alone.
    `keep` names the cache in use. A process still mapping a removed cache keeps its data (the
    files live on until unmapped); a later open rebuilds it.
    """
    root = Path(cache_root)
    limit = column_cache_limit() if max_bytes is None else max_bytes
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    now = time.time()
    caches: list[tuple[float, int, Path]] = []
    for d in root.iterdir():
        try:
            if not d.is_dir():
                continue
            if d.name.startswith(".tmp-"):
                if now - d.stat().st_mtime > STALE_TMP_S:
                    shutil.rmtree(d, ignore_errors=True)
                    removed.append(d)
                continue
            marker = d / "complete"
            if marker.exists() and (d / "info.json").exists():
                caches.append((marker.stat().st_mtime, _tree_bytes(d), d))
        except OSError:
            continue
    total = sum(size for _, size, _ in caches)
    for _, size, d in sorted(caches):  # oldest use first
        if total <= limit:
            break
        if d.name == keep:
            continue
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
        total -= size
    return removed


def _touch(marker: Path) -> None:
    """Record a use of a cache (its `complete` marker's mtime orders the clean-up)."""
    try:
        os.utime(marker)
    except OSError:
        pass  # a read-only cache still works; it just looks older to the clean-up


def _one_path(p: str | os.PathLike) -> Path:
    """A local folder as is; a dataset URL mirrored (sha256-verified) into the local cache."""
    if "://" in str(p):
        from dlo_data.remote import resolve_dataset_path

        return resolve_dataset_path(str(p))
    return Path(p)


def as_paths(paths: PathsLike) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        return [_one_path(paths)]
    out = [_one_path(p) for p in paths]
    if not out:
        raise DloDataError("no dataset folder given")
    return out


@dataclass
class EpisodeTable:
    """Every episode of the opened folders, in row order (from the manifests; nothing decoded)."""

    dataset: np.ndarray  # (E,) int64: which folder
    episode_id: np.ndarray  # (E,) int64
    start: np.ndarray  # (E,) int64: global row of s_0
    rows: np.ndarray  # (E,) int64: T + 1
    source: np.ndarray  # (E,) str
    rope_id: np.ndarray  # (E,) str
    recipe_id: np.ndarray  # (E,) str

    def __len__(self) -> int:
        return len(self.episode_id)


def _episode_table(datasets: Sequence[Dataset]) -> tuple[EpisodeTable, int]:
    parts: dict[str, list[np.ndarray]] = {k: [] for k in EpisodeTable.__dataclass_fields__}
    offset = 0
    for d, ds in enumerate(datasets):
        m = ds.manifest
        shard_start, acc = {}, offset
        for s in sorted(m.shards, key=lambda s: s.id):
            shard_start[s.id] = acc
            acc += s.rows
        idx = m.episodes
        start = np.asarray([shard_start[s] + r for s, r in zip(idx.shard, idx.row)], np.int64)
        order = np.argsort(start, kind="stable")
        parts["dataset"].append(np.full(len(idx), d, np.int64))
        parts["episode_id"].append(np.asarray(idx.id, np.int64)[order])
        parts["start"].append(start[order])
        parts["rows"].append(np.asarray(idx.rows, np.int64)[order])
        for k in ("source", "rope_id", "recipe_id"):
            parts[k].append(np.asarray(getattr(idx, k), dtype=object)[order].astype(str))
        offset = acc
    cols = {k: np.concatenate(v) if v else np.zeros(0, np.int64) for k, v in parts.items()}
    return EpisodeTable(**cols), offset


def _cache_key(datasets: Sequence[Dataset], columns: Sequence[str] = ()) -> str:
    """The manifests' content (shard sha256s, episode index) and the shard files' identity.

    Content alone would let a corrupted copy of a dataset (same manifest, bad bytes) read the
    column cache a clean copy built, and so never decode - never check - its own bytes. With
    each file's device, inode, size and mtime in the key, a copy or a rewritten file gets its
    own cache, built by a decode that checks every row group's sha256.
    """
    h = hashlib.sha256(f"dlo-data columns v{CACHE_VERSION}".encode())
    if columns:  # the default cache keeps its key
        h.update(json.dumps(list(columns)).encode())
    for ds in datasets:
        m = ds.manifest
        h.update(m.schema_version.encode())
        h.update(json.dumps([(s.id, s.rows, s.parquet.sha256) for s in m.shards]).encode())
        h.update(json.dumps(m.episodes.to_dict(), sort_keys=True).encode())
        for s in m.shards:
            st = os.stat(ds.shard_path(s.id))
            h.update(f"{st.st_dev}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:32]


def _decode_into(
    datasets: Sequence[Dataset], states: np.ndarray, action: np.ndarray, meta: np.ndarray,
    snapshot: Sequence[Manifest] | None = None, extra: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Stream every shard's row groups into the preallocated column arrays, through the
    store's reader (`Dataset.iter_blocks`: footer CRC-32 and schema version checked when the
    shard is opened, each row group's CRC-32 before it is decoded), only the columns the
    cache lays out decoded (`columns=`: no strings, no diagnostics it was not asked for).

    `snapshot` (the manifests the arrays were sized from) says which shards: a writer that
    commits between sizing and filling adds shards the arrays have no room for (`could not
    broadcast (7,70,3) into shape (0,70,3)`, issue 33), so only the snapshot's are read, and
    each must still be in the dataset's manifest on disk unchanged (a writer only appends)."""
    row = 0
    for d, ds in enumerate(datasets):
        shards = (snapshot[d] if snapshot is not None else ds.manifest).shards
        now = {s.id: s for s in (load_manifest(ds.root).shards if snapshot is not None
                                 else shards)}
        for s in sorted(shards, key=lambda s: s.id):
            cur = now.get(s.id)
            if cur is None or cur.parquet.sha256 != s.parquet.sha256:
                raise DatasetCorruptError(
                    f"shard {s.id} was replaced or removed since the dataset was opened; "
                    "open it again", file=str(ds.root))
            got = 0
            for b in ds.iter_blocks(s.id, columns=list(extra or ())):  # strings not decoded
                n = len(b.step)
                sl = slice(row + got, row + got + n)
                states[sl] = b.states
                action[sl, :, 0] = b.active
                action[sl, :, 1] = b.index
                action[sl, :, 2:] = b.delta
                meta[sl, 0] = b.episode_id
                meta[sl, 1] = b.step
                meta[sl, 2] = d
                for name, arr in (extra or {}).items():
                    arr[sl] = column_values(b.table, name)
                got += n
            if got != s.rows:
                raise DatasetCorruptError(
                    f"shard holds {got} rows, the manifest says {s.rows}",
                    file=str(ds.shard_path(s.id)))
            row += got
            _drop_resident(states, action, meta, *(extra or {}).values())


def _drop_resident(*arrays: np.ndarray) -> None:
    """Unmap the written pages of memory-mapped cache files from this process (per shard).

    The cache files are shared mappings: the kernel keeps the written data in the page cache
    and writes it back, so nothing is lost, but without this every written page stays in the
    building process's resident set and its peak RSS grows with the dataset (2.9 GiB at 2.42 M
    transitions, docs/full-scale.md). In-RAM arrays (`storage="memory"`) are left alone.
    """
    for a in arrays:
        mm = getattr(a, "_mmap", None)
        if isinstance(a, np.memmap) and mm is not None and hasattr(mm, "madvise"):
            try:
                mm.madvise(mmap.MADV_DONTNEED)
            except (OSError, ValueError, AttributeError):
                pass  # best effort: only the resident set is at stake


def _check_rows(table: EpisodeTable, meta: np.ndarray, roots: Sequence[Path]) -> None:
    """Every row must sit where the manifests' episode index puts it (id and step 0..T)."""
    expect_row = np.zeros(len(meta), dtype=bool)
    rows = table.rows
    ep_of_row = np.repeat(np.arange(len(table)), rows)
    covered = np.concatenate([np.arange(s, s + n) for s, n in zip(table.start, rows)]) if len(
        table) else np.zeros(0, np.int64)
    expect_row[covered] = True
    if not expect_row.all() or len(covered) != len(meta):
        bad = int(np.flatnonzero(~expect_row)[0]) if not expect_row.all() else 0
        d = int(meta[bad, 2])
        raise DatasetCorruptError(
            f"row {bad} belongs to no episode of the manifest's episode index",
            file=str(roots[d] / MANIFEST))
    step = covered - np.repeat(table.start, rows)
    ok = (meta[covered, 0] == table.episode_id[ep_of_row]) & (meta[covered, 1] == step)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        e = ep_of_row[i]
        raise DatasetCorruptError(
            "rows do not match the manifest's episode index",
            file=str(roots[int(table.dataset[e])] / MANIFEST),
            episode=int(table.episode_id[e]), step=int(step[i]))


_FILES = {"states": (np.float32, (N_SEG, 3)), "action": (np.float32, (2, 4)),
          "meta": (np.int64, (3,))}


def _extra_columns(columns: Sequence[str]) -> tuple[str, ...]:
    """The asked schema columns beyond states/actions/ids, checked: each once, in the schema,
    numeric (its `.npy` layout comes from its schema entry)."""
    names = tuple(dict.fromkeys(str(c) for c in columns))
    schema = current_schema()
    base = {"episode_id", "step", "state", *(f.name for f in schema.fields
                                             if f.scope == "transition")}
    for name in names:
        if name not in schema.names:
            raise DloDataError(f"columns: {name!r} is not a column of schema {schema.version} "
                               f"({', '.join(schema.names)})")
        if name in base:
            raise DloDataError(f"columns: {name!r} is always in the cache (states, action, "
                               "meta); ask only for other columns")
        try:
            column_layout(name)
        except ValueError as exc:
            raise DloDataError(f"columns: {exc}") from None
    return names


def _files(columns: Sequence[str]) -> dict[str, tuple[Any, tuple[int, ...]]]:
    """The cache's files: states, action, meta, then one per extra column (schema layout)."""
    return {**_FILES, **{name: column_layout(name) for name in columns}}


class ColumnStore:
    """Decoded columns of one or several dataset folders; picklable without its arrays."""

    def __init__(
        self,
        paths: PathsLike,
        *,
        storage: Storage = "mmap",
        cache_dir: str | os.PathLike[str] | None = None,
        columns: Sequence[str] = (),
    ) -> None:
        if storage not in ("mmap", "memory"):
            raise DloDataError(f"storage must be 'mmap' or 'memory', not {storage!r}")
        self.roots = as_paths(paths)
        self.storage = storage
        self.cache_root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.columns = _extra_columns(columns)  # before any folder is opened: bad names fail fast
        # opened once here (footers checked) and kept for the fill; a worker opens its own
        self._datasets: list[Dataset] | None = [open_dataset(r) for r in self.roots]
        self.snapshot = [ds.manifest for ds in self._datasets]  # what the arrays are sized from
        self.episodes, self.n_rows = _episode_table(self._datasets)
        self.key = _cache_key(self._datasets, self.columns)
        self._arrays: dict[str, np.ndarray] | None = None

    @property
    def manifests(self) -> list[Manifest]:
        """The typed manifests of the folders, as opened (splits: `Manifest.split_ids`)."""
        return list(self.snapshot)

    @property
    def manifests_raw(self) -> list[dict[str, Any]]:
        """The manifests as JSON dicts, for code written before `manifests`; prefer that."""
        return [m.to_dict() for m in self.snapshot]

    # -- lifecycle ------------------------------------------------------------------------
    @property
    def cache_path(self) -> Path:
        return self.cache_root / self.key

    def arrays(self) -> dict[str, np.ndarray]:
        """states (R, 70, 3), action (R, 2, 4), meta (R, 3), and each of `columns` (R, *shape);
        opened lazily, once per process."""
        if self._arrays is None:
            self._arrays = self._open()
            self._datasets = None  # filled: their open shard files are not needed any more
        return self._arrays

    def _open(self) -> dict[str, np.ndarray]:
        if self.storage == "memory":
            out = {k: np.empty((self.n_rows, *shp), dt)
                   for k, (dt, shp) in _files(self.columns).items()}
            self._fill(out)
            return out
        if not (self.cache_path / "complete").exists():
            self._build_cache()
            prune_column_caches(self.cache_root, keep=self.key)
        else:
            _touch(self.cache_path / "complete")
        out = {}
        for k in _files(self.columns):
            p = self.cache_path / f"{k}.npy"
            try:
                # copy-on-write mapping: writable for torch.from_numpy, never writes the file
                out[k] = np.load(p, mmap_mode="c")
            except (OSError, ValueError) as exc:
                raise DatasetCorruptError(f"unreadable column cache ({exc}); delete it",
                                          file=str(p)) from exc
            if out[k].shape[0] != self.n_rows:
                raise DatasetCorruptError("column cache has the wrong row count; delete it",
                                          file=str(p))
        return out

    def _fill(self, out: dict[str, np.ndarray]) -> None:
        datasets = self._datasets or [open_dataset(r) for r in self.roots]
        _decode_into(datasets, out["states"], out["action"], out["meta"], self.snapshot,
                     {k: out[k] for k in self.columns})
        _check_rows(self.episodes, out["meta"], self.roots)

    def _build_cache(self) -> None:
        """Decode into a temporary folder, then rename it into place (safe against races)."""
        try:
            self.cache_root.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{self.key}-", dir=self.cache_root))
        except OSError as exc:
            raise DloDataError(
                f"cannot write the column cache ({exc.strerror}); pass cache_dir=... or set "
                "DLO_DATA_CACHE to a writable folder, or use storage='memory'",
                file=str(self.cache_root)) from exc
        try:
            out: dict[str, Any] = {  # np.memmap each (flushed below)
                k: np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=dt,
                                             shape=(self.n_rows, *shp))
                for k, (dt, shp) in _files(self.columns).items()
            }
            self._fill(out)
            for a in out.values():
                a.flush()
            del out
            info = {"roots": [str(r) for r in self.roots], "rows": self.n_rows,
                    "version": CACHE_VERSION}
            (tmp / "info.json").write_text(json.dumps(info))
            (tmp / "complete").write_text("")
            try:
                os.replace(tmp, self.cache_path)
            except OSError:
                if not (self.cache_path / "complete").exists():
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_arrays"] = None  # workers reopen (memory-map) instead of unpickling arrays
        state["_datasets"] = None  # open files do not travel; a worker that decodes reopens
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.setdefault("columns", ())  # pickled before extra columns existed
        self.__dict__.update(state)

    # -- selection --------------------------------------------------------------------------
    def select(
        self,
        *,
        source: str | Sequence[str] | None = None,
        rope: str | Sequence[str] | None = None,
        recipe: str | Sequence[str] | None = None,
        episodes: Sequence[int] | Mapping[int, Sequence[int]] | None = None,
        split: str | None = None,
        splits: Mapping[str, Sequence[int]] | None = None,
    ) -> np.ndarray:
        """Positions (into `self.episodes`) of the episodes every given filter keeps."""
        t = self.episodes
        keep = np.ones(len(t), dtype=bool)
        for values, col in ((source, t.source), (rope, t.rope_id), (recipe, t.recipe_id)):
            if values is not None:
                keep &= np.isin(col, [values] if isinstance(values, str) else list(values))
        if episodes is not None:
            keep &= _id_mask(t, episodes)
        if split is not None:
            keep &= _split_mask(t, split, splits, self.roots, self.snapshot)
        elif splits is not None:
            raise DloDataError("splits given without a split name to pick")
        return np.flatnonzero(keep)


def _id_mask(t: EpisodeTable, episodes: Sequence[int] | Mapping[int, Sequence[int]]) -> np.ndarray:
    """A plain id list applies to every folder; a mapping {folder index: ids} to each folder."""
    if isinstance(episodes, Mapping):
        keep = np.zeros(len(t), dtype=bool)
        for d, ids in episodes.items():
            keep |= (t.dataset == int(d)) & np.isin(t.episode_id, np.asarray(list(ids), np.int64))
        return keep
    return np.isin(t.episode_id, np.asarray(list(episodes), np.int64))


def split_ids(manifest: Manifest | Mapping[str, Any], split: str) -> list[int] | None:
    """Episode ids of `split` from a manifest (typed, or as its JSON dict): a top-level `splits`
    block {split: ids}, or a release's `source.release.splits` {config: {split: {episode_ids:
    [...]}}} (all configs); None when it names no such split. Parsed by the store
    (`dlo_data.store.manifest.split_episode_ids`); ids that are not integers are an error."""
    if isinstance(manifest, Manifest):
        return manifest.split_ids(split)
    return split_episode_ids(manifest.get("splits"), parse_source(manifest.get("source")),
                             split)


def _split_mask(
    t: EpisodeTable,
    split: str,
    splits: Mapping[str, Sequence[int]] | None,
    roots: Sequence[Path],
    manifests: Sequence[Manifest],
) -> np.ndarray:
    """An explicit {split: ids} mapping wins; else each folder's manifest `splits` block."""
    if splits is not None:
        if split not in splits:
            raise DloDataError(f"split {split!r} not among the given splits {sorted(splits)}")
        return np.isin(t.episode_id, np.asarray(list(splits[split]), np.int64))
    keep = np.zeros(len(t), dtype=bool)
    for d, (root, m) in enumerate(zip(roots, manifests)):
        ids = m.split_ids(split)
        if ids is None:
            raise DloDataError(
                f"no split {split!r} in the manifest (neither 'splits' nor "
                "'source.release.splits'): splits exist in releases (dlo-data release); for a "
                "plain dataset leave split out or pass splits={...}",
                file=str(root / MANIFEST))
        keep |= (t.dataset == d) & np.isin(t.episode_id, np.asarray(ids, np.int64))
    return keep
