"""Read a dataset folder: episodes, transitions and K-step windows as numpy views.

Each Parquet row group (whole episodes by construction) is decoded once into Arrow buffers; the
state arrays handed out are zero-copy numpy views of those buffers, and transitions / windows
are slices and stride tricks over them, never copies.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dlo_data.errors import DatasetCorruptError, DloDataError, SchemaVersionError
from dlo_data.records import EpisodeRecord
from dlo_data.schema import current_schema
from dlo_data.store.arrow_table import decode_rows, diagnostics_of, scalar_view
from dlo_data.store.integrity import file_violations, footer_violations
from dlo_data.store.manifest import Manifest, load_manifest
from dlo_data.store.parquet_shard import open_checked_shard, read_row_groups

N_SEG = current_schema().n_segments


@dataclass
class Block:
    """One decoded row group: columns as numpy (states zero-copy) plus its Arrow table."""

    table: pa.Table
    first_row: int  # row offset of this block within its shard
    states: np.ndarray  # (rows, 70, 3) float32 view
    episode_id: np.ndarray
    step: np.ndarray
    active: np.ndarray  # (rows, 2) bool; False on last rows
    index: np.ndarray  # (rows, 2) int16
    delta: np.ndarray  # (rows, 2, 2) float32 view

    @classmethod
    def from_table(cls, table: pa.Table, first_row: int) -> Block:
        rows = decode_rows(table, N_SEG)
        return cls(table=table, first_row=first_row, states=rows.states,
                   episode_id=rows.episode_id, step=rows.step, active=rows.active,
                   index=rows.index, delta=rows.delta)


@dataclass
class Episode:
    """One episode: states (T+1, 70, 3) view and actions (T, ...)."""

    episode_id: int
    states: np.ndarray
    active: np.ndarray
    index: np.ndarray
    delta: np.ndarray
    timestamps: np.ndarray
    source: str
    rope_id: str
    recipe_id: str
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_transitions(self) -> int:
        return self.states.shape[0] - 1

    def to_record(self) -> EpisodeRecord:
        return EpisodeRecord(
            episode_id=self.episode_id, states=np.array(self.states), active=self.active.copy(),
            index=self.index.copy(), delta=self.delta.copy(), source=self.source,
            rope_id=self.rope_id, recipe_id=self.recipe_id, timestamps=self.timestamps.copy(),
            diagnostics={k: v.copy() for k, v in self.diagnostics.items()}, meta=dict(self.meta),
        )


@dataclass
class Transitions:
    """(s_t, u_t, s_t+1) of one episode as views: state[t] -> next_state[t] under action t."""

    episode_id: int
    state: np.ndarray  # (T, 70, 3)
    next_state: np.ndarray  # (T, 70, 3)
    active: np.ndarray  # (T, 2)
    index: np.ndarray  # (T, 2)
    delta: np.ndarray  # (T, 2, 2)


@dataclass
class Windows:
    """All K-step windows of one episode as strided views (no copies)."""

    episode_id: int
    states: np.ndarray  # (W, K+1, 70, 3)
    active: np.ndarray  # (W, K, 2)
    index: np.ndarray  # (W, K, 2)
    delta: np.ndarray  # (W, K, 2, 2)


READER_CACHE_ENV = "DLO_DATA_READER_CACHE_MB"
DEFAULT_READER_CACHE_MB = 512


def env_size_bytes(name: str, default: float, unit: str) -> int:
    """A size budget from environment variable `name`, in `unit` ("megabytes" or "gigabytes"),
    as bytes; `default` when unset; a value that is not a number is one clear error."""
    raw = os.environ.get(name, "")
    try:
        value = float(raw) if raw.strip() else float(default)
    except ValueError:
        raise DloDataError(f"{name} must be a number of {unit}, not {raw!r}") from None
    return max(int(value * (1 << (20 if unit == "megabytes" else 30))), 0)


def reader_cache_bytes() -> int:
    """The decoded-shard budget of one open dataset: `$DLO_DATA_READER_CACHE_MB` (default 512)."""
    return env_size_bytes(READER_CACHE_ENV, DEFAULT_READER_CACHE_MB, "megabytes")


class ShardCache:
    """Decoded shards by id, least recently used dropped beyond a byte budget.

    Without a bound, reading a whole dataset episode by episode (release, export, stats) kept
    every decoded shard, so memory grew with the dataset. The shard in use is always kept,
    even when it alone exceeds the budget; arrays already handed out stay valid after eviction
    (they hold their own reference to the Arrow buffers).
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[int, tuple[list[Block], int]] = OrderedDict()
        self.bytes = 0

    def __contains__(self, shard_id: object) -> bool:
        return shard_id in self._items

    def __len__(self) -> int:
        return len(self._items)

    def get(self, shard_id: int) -> list[Block] | None:
        item = self._items.get(shard_id)
        if item is None:
            return None
        self._items.move_to_end(shard_id)
        return item[0]

    def put(self, shard_id: int, blocks: list[Block]) -> None:
        size = sum(b.table.nbytes for b in blocks)
        old = self._items.pop(shard_id, None)
        if old is not None:
            self.bytes -= old[1]
        self._items[shard_id] = (blocks, size)
        self.bytes += size
        while self.bytes > self.max_bytes and len(self._items) > 1:
            _, (_, freed) = self._items.popitem(last=False)
            self.bytes -= freed


class Dataset:
    """A dataset folder opened for reading; shards are decoded lazily and cached (bounded:
    `$DLO_DATA_READER_CACHE_MB`, see `ShardCache`)."""

    def __init__(self, root: str | Path, *, verify: str = "fast") -> None:
        self.root = Path(root)
        self.manifest: Manifest = load_manifest(self.root)
        self.rules = self.manifest.action_rules
        self._blocks = ShardCache(reader_cache_bytes())
        idx = self.manifest.episodes
        self.episode_ids = np.asarray(idx.id, dtype=np.int64)
        self._ep_shard = np.asarray(idx.shard, dtype=np.int64)
        self._ep_row = np.asarray(idx.row, dtype=np.int64)
        self._ep_rows = np.asarray(idx.rows, dtype=np.int64)
        self._pos = {int(e): i for i, e in enumerate(self.episode_ids)}
        self._shards = {s.id: s for s in self.manifest.shards}
        if verify not in ("none", "fast", "full"):
            raise ValueError("verify must be 'none', 'fast' or 'full'")
        if verify != "none":
            self._verify(full=verify == "full")

    def _verify(self, *, full: bool) -> None:
        """Raise the first fault `dlo-data validate` would report about the files."""
        problems = [v for v in file_violations(self.root, self.manifest, hash_files=full)
                    if v.severity == "error"]
        problems += footer_violations(self.root, self.manifest)
        if problems:
            p = problems[0]
            more = (f" (+{len(problems) - 1} more; run dlo-data validate)"
                    if len(problems) > 1 else "")
            cls = SchemaVersionError if p.rule == "schema_version" else DatasetCorruptError
            raise cls(f"{p.message}{more}", file=str(self.root / p.file) if p.file else None)

    # -- sizes ------------------------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return len(self.episode_ids)

    @property
    def n_transitions(self) -> int:
        return int((self._ep_rows - 1).sum())

    def __len__(self) -> int:
        return self.n_episodes

    def __repr__(self) -> str:
        return (f"Dataset({str(self.root)!r}, episodes={self.n_episodes}, "
                f"transitions={self.n_transitions}, schema={self.manifest.schema_version})")

    # -- shard access -----------------------------------------------------------------------
    def shard_path(self, shard_id: int) -> Path:
        return self.root / self._shards[shard_id].parquet.path

    def blocks(self, shard_id: int) -> list[Block]:
        """Decoded row groups of one shard (cached, least recently used dropped first)."""
        cached = self._blocks.get(shard_id)
        if cached is None:
            path = self.shard_path(shard_id)
            footer = self._shards[shard_id].footer_crc32
            open_checked_shard(path, footer_crc32=footer)  # footer CRC-32 + version
            tables = read_row_groups(path, footer_crc32=footer)  # each group's CRC-32 checked
            blocks, first = [], 0
            for t in tables:
                try:
                    blocks.append(Block.from_table(t, first))
                except (KeyError, pa.ArrowInvalid) as exc:
                    raise DatasetCorruptError(f"column layout differs from the schema ({exc})",
                                              file=str(path)) from exc
                first += t.num_rows
            self._blocks.put(shard_id, blocks)
            return blocks
        return cached

    def _locate(self, episode_id: int) -> tuple[Block, int, int]:
        try:
            i = self._pos[int(episode_id)]
        except KeyError:
            raise DatasetCorruptError(f"no episode {episode_id} in this dataset",
                                      file=str(self.root)) from None
        shard, row, rows = int(self._ep_shard[i]), int(self._ep_row[i]), int(self._ep_rows[i])
        for b in self.blocks(shard):
            if b.first_row <= row < b.first_row + len(b.step):
                local = row - b.first_row
                if local + rows > len(b.step):
                    break
                return b, local, rows
        raise DatasetCorruptError(
            f"episode {episode_id} not found at rows {row}..{row + rows} of its shard",
            file=str(self.shard_path(shard)),
        )

    # -- episodes / transitions / windows ---------------------------------------------------
    def episode(self, episode_id: int, *, diagnostics: bool = True) -> Episode:
        b, r, n = self._locate(episode_id)
        sl = slice(r, r + n)
        t = b.table.slice(r, n)
        runs_on = r + n < len(b.step) and int(b.episode_id[r + n]) == int(episode_id)
        if (int(b.episode_id[r]) != int(episode_id) or runs_on
                or not np.array_equal(b.step[sl], np.arange(n))):
            raise DatasetCorruptError(
                f"rows of episode {episode_id} do not match the manifest's episode index",
                file=str(self.shard_path(int(self._ep_shard[self._pos[int(episode_id)]]))),
            )
        diag: dict[str, np.ndarray] = {}
        if diagnostics:  # diagnostics belong to transitions (no last row), quality to states
            diag = {name: v if name.startswith("perception") else v[:-1]
                    for name, v in diagnostics_of(t).items()}
        return Episode(
            episode_id=int(episode_id),
            states=b.states[sl],
            active=b.active[r : r + n - 1],
            index=b.index[r : r + n - 1],
            delta=b.delta[r : r + n - 1],
            timestamps=scalar_view(t.column("timestamp")),
            source=t.column("source")[0].as_py(),
            rope_id=t.column("rope_id")[0].as_py(),
            recipe_id=t.column("recipe_id")[0].as_py(),
            diagnostics=diag,
            meta=self.manifest.episode_meta.get(str(int(episode_id)), {}),
        )

    def episodes(self, *, diagnostics: bool = False) -> Iterator[Episode]:
        for e in self.episode_ids:
            yield self.episode(int(e), diagnostics=diagnostics)

    def transitions(self) -> Iterator[Transitions]:
        """Per episode: (s_t, u_t, s_t+1) as views."""
        for e in self.episode_ids:
            b, r, n = self._locate(int(e))
            yield Transitions(
                int(e), b.states[r : r + n - 1], b.states[r + 1 : r + n],
                b.active[r : r + n - 1], b.index[r : r + n - 1], b.delta[r : r + n - 1],
            )

    def windows(self, k: int) -> Iterator[Windows]:
        """Per episode: every window of k consecutive transitions (episodes shorter are skipped)."""
        from numpy.lib.stride_tricks import sliding_window_view as swv

        if k < 1:
            raise ValueError("k must be >= 1")
        for e in self.episode_ids:
            b, r, n = self._locate(int(e))
            if n - 1 < k:
                continue
            states = swv(b.states[r : r + n], k + 1, axis=0)  # (W, 70, 3, k+1)
            yield Windows(
                int(e),
                np.moveaxis(states, -1, 1),
                np.moveaxis(swv(b.active[r : r + n - 1], k, axis=0), -1, 1),
                np.moveaxis(swv(b.index[r : r + n - 1], k, axis=0), -1, 1),
                np.moveaxis(swv(b.delta[r : r + n - 1], k, axis=0), -1, 1),
            )

    def arrays(self) -> dict[str, np.ndarray]:
        """The whole dataset as contiguous arrays (one copy): states (rows, 70, 3) and friends.

        Also `transition_rows`: the row of s_t for every transition (s_t+1 is the next row).
        """
        parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("states", "episode_id", "step", "active", "index", "delta")
        }
        for sid in sorted(self._shards):
            for b in self.blocks(sid):
                for k in parts:
                    parts[k].append(getattr(b, k))
        out = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in parts.items()}
        if len(out["episode_id"]):
            nxt = np.r_[out["episode_id"][1:] == out["episode_id"][:-1], False]
            out["transition_rows"] = np.flatnonzero(nxt)
        else:
            out["transition_rows"] = np.zeros(0, dtype=np.int64)
        return out


def open_dataset(path: str | Path, *, verify: str = "fast") -> Dataset:
    """Open a local dataset folder written by dlo-data (URLs: `dlo_data.open_dataset`).

    `verify`: "fast" (default) checks that every shard exists with its recorded size, that no
    unknown file is present and that every footer has a readable schema version and (for shards
    written with read checksums) its recorded CRC-32; "full" adds whole-file sha256 checksums;
    "none" trusts the manifest. Whatever `verify` says, every row group of a shard with read
    checksums is checked against its CRC-32 when it is decoded (`dlo_data.store.checksums`), so
    a corrupted byte raises `DatasetCorruptError` naming the shard instead of reading wrong.
    Faults raise `DloDataError` subclasses with the same message `dlo-data validate` prints.
    The store reads folders only; `dlo_data.opener` (above it) resolves URLs.
    """
    return Dataset(path, verify=verify)
