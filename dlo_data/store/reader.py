"""Read a dataset: episodes, transitions and K-step windows as numpy views.

Each Parquet row group (whole episodes by construction) is decoded once into Arrow buffers; the
state arrays handed out are zero-copy numpy views of those buffers, and transitions / windows
are slices and stride tricks over them, never copies. Where the decoded row groups come from is
the dataset's `BlockSource` (`dlo_data.store.sources`): local shard files by default; the
facade `dlo_data.open_dataset` hands in a row-group or remote source instead.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.errors import DatasetCorruptError, SchemaVersionError
from dlo_data.records import EpisodeRecord
from dlo_data.store.arrow_table import diagnostics_of, scalar_view
from dlo_data.store.integrity import Violation, file_violations, footer_violations
from dlo_data.store.manifest import Manifest, load_manifest
from dlo_data.store.sources import Block, BlockSource, LocalShards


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


class UncheckedShardsWarning(UserWarning):
    """A dataset whose shards were written before read checksums (issue 33): reads of them
    are not checked, so corruption reads silently wrong."""


class Dataset:
    """A dataset opened for reading: its manifest from `root`, its decoded row groups from
    `source` (default `LocalShards(root)`: shards decoded lazily and cached, bounded by
    `$DLO_DATA_READER_CACHE_MB`)."""

    def __init__(self, root: str | Path, *, verify: str = "fast",
                 source: BlockSource | None = None) -> None:
        self.root = Path(root)
        self.manifest: Manifest = load_manifest(self.root)
        self.rules = self.manifest.action_rules
        self.source: BlockSource = source if source is not None else LocalShards(self.root)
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
        unchecked: list[Violation] = []
        # opened through the source, which keeps them open: the reads check no footer again
        opener = self.source.open_shard if isinstance(self.source, LocalShards) else None
        for v in footer_violations(self.root, self.manifest, opener):
            (problems if v.severity == "error" else unchecked).append(v)
        if unchecked and not problems and not full:
            warnings.warn(UncheckedShardsWarning(
                f"{self.root}: {len(unchecked)} of {len(self.manifest.shards)} shard(s) carry no "
                f"read checksums (written before them, e.g. {unchecked[0].file}): a corrupted "
                "byte in them is read without an error; `dlo-data validate` and "
                "open_dataset(verify=\"full\") check their sha256, `dlo-data upgrade "
                f"{self.root}` rewrites them with checksums"), stacklevel=4)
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
        via = "" if type(self.source) is LocalShards else f", source={self.source!r}"
        return (f"Dataset({str(self.root)!r}, episodes={self.n_episodes}, "
                f"transitions={self.n_transitions}, schema={self.manifest.schema_version}{via})")

    # -- shard access -----------------------------------------------------------------------
    def shard_path(self, shard_id: int) -> Path:
        """A local file with shard `shard_id`'s Parquet bytes (a remote source fetches it)."""
        return self.source.shard_path(self._shards[shard_id])

    def blocks(self, shard_id: int) -> list[Block]:
        """Decoded row groups of one shard (the source caches them)."""
        return self.source.shard_blocks(self._shards[shard_id])

    def iter_blocks(self, shard_id: int, columns: Sequence[str] | None = None
                    ) -> Iterator[Block]:
        """Decoded row groups of one shard in turn, none kept (stream a dataset once).

        `columns=None` decodes every column; a list decodes only what a `Block` needs
        (`sources.BLOCK_COLUMNS`) and these, so a consumer that wants states and actions skips
        decoding the strings and diagnostics (the torch column cache: `columns=[]`, or its extra
        columns). A named column the shard lacks is absent from `Block.table`."""
        return self.source.iter_blocks(self._shards[shard_id], columns)

    def _locate(self, episode_id: int) -> tuple[Block, int, int]:
        """The block holding an episode, the episode's first row in it, and its row count."""
        try:
            i = self._pos[int(episode_id)]
        except KeyError:
            raise DatasetCorruptError(f"no episode {episode_id} in this dataset",
                                      file=str(self.root)) from None
        shard, row, rows = int(self._ep_shard[i]), int(self._ep_row[i]), int(self._ep_rows[i])
        b = self.source.episode_block(self._shards[shard], int(episode_id), row, rows)
        return b, row - b.first_row, rows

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


def open_dataset(path: str | Path, *, verify: str = "fast",
                 source: BlockSource | None = None) -> Dataset:
    """Open a local dataset folder written by dlo-data (URLs: `dlo_data.open_dataset`).

    `verify`: "fast" (default) checks that every shard exists with its recorded size, that no
    unknown file is present and that every footer has a readable schema version and (for shards
    written with read checksums) its recorded CRC-32; "full" adds whole-file sha256 checksums;
    "none" trusts the manifest. Whatever `verify` says, every row group of a shard with read
    checksums is checked against its CRC-32 when it is decoded (`dlo_data.store.checksums`), so
    a corrupted byte raises `DatasetCorruptError` naming the shard instead of reading wrong.
    Faults raise `DloDataError` subclasses with the same message `dlo-data validate` prints.
    `source` (default: `LocalShards`, whole shards decoded on first read) is where the decoded
    row groups come from (`dlo_data.store.sources`). The store reads folders only;
    `dlo_data.opener` (above it) resolves URLs and picks a remote source.
    """
    return Dataset(path, verify=verify, source=source)
