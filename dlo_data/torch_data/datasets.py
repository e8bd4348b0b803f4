"""Map-style PyTorch datasets over dlo-data folders: transitions, k-step windows, whole episodes.

Every dataset is an index (positions -> first row) over the flat columns of `ColumnStore`.
`ds[i]` returns one item; `ds[positions]` (a 1-D int array, list or tensor) returns a whole batch,
gathered with one `index_select` per column from strided views of the state buffer: the
(s_t, s_t+1) pair or the k+1 states of a window are contiguous rows, so a batch is one gather of
B blocks, not B * (k+1) lookups. Use `make_loader` (collate.py) to get a DataLoader on that path.

Item keys (batched: a leading B), N = 70, dtypes float32 unless said:
  TransitionDataset: state (N, 3), next_state (N, 3) [views of one (2, N, 3) buffer],
    action (2, 4) raw command per hand (active, index, dx, dy), active (2,) bool,
    index (2,) int64, delta (2, 2), episode_id () int64, step () int64 (t), dataset () int64.
  WindowDataset(k): states (k+1, N, 3), action (k, 2, 4), active (k, 2), index (k, 2),
    delta (k, 2, 2), mask (k,) bool (transition valid; all True unless pad), episode_id, step
    (of the first state), dataset.
  EpisodeDataset: as WindowDataset with k = T of the episode (a batch pads to its longest
    episode; padded states repeat the last state, padded actions are 0) plus length () int64.
  Optional `features`: "target" (.., 2, 3), "phi" (.., N, 12), "displacement" (.., N, 3) =
    s_t+1 - s_t; per transition, see features.py.
  Optional `columns`: schema columns beyond those (a diagnostic such as `settle_time`, or a
    column a newer schema adds, docs in dlo_data/store/__init__.py), each under its own name
    in its schema layout (dtype, per-row shape `S`), raw (never normalised), laid out from
    its schema entry alone: a "diagnostic" column belongs to a transition, like `action`:
    TransitionDataset (S), WindowDataset (k, S), EpisodeDataset (T, S) with padded
    transitions 0; any other scope (quality, timestamp) to a state, like `states`:
    TransitionDataset (2, S) = (s_t, s_t+1), WindowDataset (k+1, S), EpisodeDataset (T+1, S)
    padded by repeating the last state's value. Not asked for, nothing of it is built or
    gathered (the default batch is unchanged).
`normalizer=True` uses a release's train-only stats (meta/stats.json), else the manifests'.
With a `normalizer`, states, target (re-zeroed for idle hands), delta and displacement are
normalised; `action` stays raw; phi is built from the normalised target.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, get_worker_info

import dlo_data.torch_data.features as F
from dlo_data.errors import DloDataError
from dlo_data.schema import current_schema
from dlo_data.stats import Normalizer, training_stats
from dlo_data.torch_data.columns import ColumnStore, PathsLike, Storage

FEATURES = ("target", "phi", "displacement")
# keys a batch may hold already: an extra column may not take one of them
ITEM_KEYS = frozenset({"state", "next_state", "states", "action", "active", "index", "delta",
                       "mask", "length", "episode_id", "step", "dataset", *FEATURES})
Batch = dict[str, torch.Tensor]
_BASE = ("states", "action", "meta")


@dataclass
class TorchColumns:
    """The column arrays as torch tensors on one device (CPU views of the memory map, or GPU).

    `extra`: the schema columns asked for beyond these (`columns=`), name -> (R, *shape)."""

    states: torch.Tensor  # (R, N, 3) float32
    action: torch.Tensor  # (R, 2, 4) float32
    meta: torch.Tensor  # (R, 3) int64
    extra: dict[str, torch.Tensor] = field(default_factory=dict)

    @classmethod
    def from_numpy(cls, arrays: Mapping[str, np.ndarray]) -> TorchColumns:
        return cls(*(torch.from_numpy(arrays[k]) for k in _BASE),
                   {k: torch.from_numpy(v) for k, v in arrays.items() if k not in _BASE})

    def to(self, device: torch.device | str) -> TorchColumns:
        return TorchColumns(self.states.to(device), self.action.to(device), self.meta.to(device),
                            {k: v.to(device) for k, v in self.extra.items()})

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size()
                   for t in (self.states, self.action, self.meta, *self.extra.values()))

    def windows(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Strided views: states (R-k, k+1, N, 3) and actions (R-k+1, k, 2, 4), no copy."""
        r, n, _ = self.states.shape
        s = self.states.as_strided((max(r - k, 0), k + 1, n, 3), (n * 3, n * 3, 3, 1))
        a = self.action.as_strided((max(r - k + 1, 0), k, 2, 4), (8, 8, 4, 1))
        return s, a


def _runs(col: torch.Tensor, k: int) -> torch.Tensor:
    """Strided view (R-k+1, k, *shape) of a contiguous (R, *shape) column: run i is rows
    i..i+k-1, no copy (as `TorchColumns.windows` for states and actions)."""
    r, *shape = col.shape
    row = col.stride(0)
    return col.as_strided((max(r - k + 1, 0), k, *shape), (row, row, *col.stride()[1:]))


class _BufferPool:
    """Reuses CPU batch buffers that nothing outside the pool references any more.

    A fresh multi-megabyte buffer per batch page-faults on first write (and malloc maps those
    above its threshold anew every time), which costs as much as the gather. A buffer is handed
    out again only when its storage has no other user (no tensor, view or numpy array of an
    earlier batch is alive), so reuse is never visible to the caller.
    """

    def __init__(self, per_shape: int = 4, shapes: int = 16) -> None:
        self.per_shape, self.shapes = per_shape, shapes
        self._bufs: dict[tuple[tuple[int, ...], torch.dtype], list[torch.Tensor]] = {}

    @staticmethod
    def _free(t: torch.Tensor) -> bool:
        # 2 = the pool's own tensor + the temporary storage object of this call
        return torch._C._storage_Use_Count(t.untyped_storage()._cdata) <= 2

    def get(self, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        key = (tuple(shape), dtype)
        bufs = self._bufs.get(key)
        if bufs is None:
            if len(self._bufs) >= self.shapes:
                self._bufs.clear()
            bufs = self._bufs[key] = []
        for b in bufs:
            if self._free(b):
                return b.view(b.shape)  # a new tensor object, so the caller's use is counted
        b = torch.empty(shape, dtype=dtype)
        if len(bufs) < self.per_shape:
            bufs.append(b)
        return b.view(b.shape)


_POOL = _BufferPool()


def _empty(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    if device.type == "cpu":
        return _POOL.get(shape, dtype)
    return torch.empty(shape, dtype=dtype, device=device)


def _pack_shared(batch: Batch) -> Batch:
    """Copy a batch into ONE shared-memory block (inside a DataLoader worker).

    Torch sends every storage of a batch to the main process as its own shared-memory segment
    and file descriptor; a dozen small ones per batch cost more than the gather itself. One
    block per batch keeps the worker path close to one memcpy per batch. Views stay views.
    """
    places: dict[int, int] = {}
    total = 0
    for t in batch.values():
        st = t.untyped_storage()
        if st.data_ptr() not in places:
            total = -(-total // 64) * 64
            places[st.data_ptr()] = total
            total += st.nbytes()
    arena = torch.UntypedStorage._new_shared(max(total, 1))
    raw = torch.empty(0, dtype=torch.uint8).set_(arena, 0, (max(total, 1),), (1,))
    copied: set[int] = set()
    out: Batch = {}
    for k, t in batch.items():
        st = t.untyped_storage()
        off = places[st.data_ptr()]
        if st.data_ptr() not in copied:
            src = torch.empty(0, dtype=torch.uint8).set_(st, 0, (st.nbytes(),), (1,))
            raw[off : off + st.nbytes()].copy_(src)
            copied.add(st.data_ptr())
        out[k] = torch.empty(0, dtype=t.dtype).set_(
            arena, off // t.element_size() + t.storage_offset(), t.shape, t.stride())
    return out


def _take(src: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    out = _empty((rows.shape[0], *src.shape[1:]), src.dtype, src.device)
    return torch.index_select(src, 0, rows, out=out)


def _resolve_normalizer(
    normalizer: Normalizer | bool | None, store: ColumnStore
) -> Normalizer | None:
    if normalizer is None or normalizer is False:
        return None
    if normalizer is True:  # train-only stats of a release, else the manifests' stats
        return Normalizer.from_stats(training_stats(store.roots))
    if isinstance(normalizer, Normalizer):
        return normalizer
    raise DloDataError(f"normalizer must be a Normalizer or a bool, not {type(normalizer)!r}")


class _ColumnDataset(Dataset[Batch]):
    """Shared machinery: filters, lazy columns, batch/item dispatch, features, normalisation."""

    def __init__(
        self,
        paths: PathsLike,
        *,
        source: str | Sequence[str] | None = None,
        rope: str | Sequence[str] | None = None,
        recipe: str | Sequence[str] | None = None,
        split: str | None = None,
        splits: Mapping[str, Sequence[int]] | None = None,
        episodes: Sequence[int] | Mapping[int, Sequence[int]] | None = None,
        features: Sequence[str] = (),
        normalizer: Normalizer | bool | None = None,
        storage: Storage = "mmap",
        cache_dir: str | os.PathLike[str] | None = None,
        target_z: float | None = None,
        tau: float = F.TAU,
        columns: Sequence[str] = (),
    ) -> None:
        unknown = set(features) - set(FEATURES)
        if unknown:
            raise DloDataError(f"unknown features {sorted(unknown)}; choose from {FEATURES}")
        if isinstance(columns, str):
            columns = (columns,)
        taken = sorted(ITEM_KEYS & set(columns))
        if taken:
            raise DloDataError(f"columns: {taken} would replace the item keys of that name")
        self.store = ColumnStore(paths, storage=storage, cache_dir=cache_dir, columns=columns)
        schema = current_schema()
        # name -> True for a per-transition column (aligned with actions), False per state
        self.extra_columns: dict[str, bool] = {
            name: schema.field(name).scope == "diagnostic" for name in self.store.columns}
        self.episode_positions = self.store.select(
            source=source, rope=rope, recipe=recipe, episodes=episodes, split=split, splits=splits)
        self.features = tuple(features)
        self.normalizer = _resolve_normalizer(normalizer, self.store)
        self.target_z, self.tau = target_z, tau
        t = self.store.episodes
        sel = self.episode_positions
        self._tables = self._build_tables(t.start[sel], t.rows[sel] - 1)
        self._cols: TorchColumns | None = None
        self._tables_t: dict[str, torch.Tensor] | None = None

    # -- subclass hooks ---------------------------------------------------------------------
    def _build_tables(self, start: np.ndarray, n_trans: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def gather(self, pos: torch.Tensor, cols: TorchColumns, tables: dict[str, torch.Tensor]
               ) -> Batch:
        raise NotImplementedError

    # -- columns ----------------------------------------------------------------------------
    def columns(self) -> TorchColumns:
        """CPU tensors over the column arrays (memory-mapped); opened once per process."""
        if self._cols is None:
            self._cols = TorchColumns.from_numpy(self.store.arrays())
        return self._cols

    def tables(self) -> dict[str, torch.Tensor]:
        if self._tables_t is None:
            self._tables_t = {k: torch.from_numpy(v) for k, v in self._tables.items()}
        return self._tables_t

    @property
    def n_episodes(self) -> int:
        return len(self.episode_positions)

    def __len__(self) -> int:
        return len(self._tables["start"])

    def __repr__(self) -> str:
        roots = ", ".join(str(r) for r in self.store.roots)
        extra = f", k={self.k}" if hasattr(self, "k") else ""
        return (f"{type(self).__name__}([{roots}]{extra}, items={len(self):,}, "
                f"episodes={self.n_episodes:,}, features={self.features})")

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cols"] = None  # reopened lazily in the worker: nothing big is pickled
        state["_tables_t"] = None
        return state

    def __getitem__(self, key: Any) -> Batch:
        if isinstance(key, (int, np.integer)) or (isinstance(key, torch.Tensor) and key.ndim == 0):
            i = int(key)
            n = len(self)
            if not -n <= i < n:
                raise IndexError(f"index {i} out of range for {type(self).__name__} of {n}")
            batch = self.gather(torch.tensor([i % n]), self.columns(), self.tables())
            item = {k: v[0] for k, v in batch.items()}
            return _pack_shared(item) if get_worker_info() is not None else item
        return self.batch(key)

    def batch(self, positions: Any) -> Batch:
        """A whole batch for positions (1-D ints): one gather per column."""
        if isinstance(positions, slice):
            positions = range(*positions.indices(len(self)))
        pos = torch.as_tensor(np.asarray(positions, dtype=np.int64)) if not isinstance(
            positions, torch.Tensor) else positions.long()
        if pos.ndim != 1:
            raise IndexError("batch positions must be 1-D")
        if pos.numel() and (int(pos.min()) < 0 or int(pos.max()) >= len(self)):
            raise IndexError(f"positions outside 0..{len(self) - 1}")
        batch = self.gather(pos, self.columns(), self.tables())
        return _pack_shared(batch) if get_worker_info() is not None else batch

    # -- extra columns (`columns=`) ------------------------------------------------------------
    def _extra_runs(self, cols: TorchColumns, rows: torch.Tensor, k: int | None) -> Batch:
        """Each extra column over the runs starting at `rows`: k transitions or k+1 states
        (strided views, one gather each); k None is a transition batch: the row itself for
        a per-transition column, (s_t, s_t+1) for a per-state one."""
        out: Batch = {}
        for name, per_transition in self.extra_columns.items():
            col = cols.extra[name]
            if k is None:
                out[name] = _take(col, rows) if per_transition else _take(_runs(col, 2), rows)
            else:
                out[name] = _take(_runs(col, k if per_transition else k + 1), rows)
        return out

    def _extra_padded(self, cols: TorchColumns, srows: torch.Tensor, arows: torch.Tensor,
                      mask: torch.Tensor) -> Batch:
        """Each extra column at the padded rows of `_padded_rows`: per-state columns repeat
        the last state's value, per-transition ones are 0 past the episode's end."""
        out: Batch = {}
        b, k = mask.shape
        for name, per_transition in self.extra_columns.items():
            col = cols.extra[name]
            shape = col.shape[1:]
            if per_transition:
                v = _take(col, arows.reshape(-1)).view(b, k, *shape)
                v.masked_fill_(~mask.view(b, k, *(1,) * len(shape)), 0)
            else:
                v = _take(col, srows.reshape(-1)).view(b, k + 1, *shape)
            out[name] = v
        return out

    # -- shared post-processing -------------------------------------------------------------
    def _finish(self, states: torch.Tensor, action: torch.Tensor, first: torch.Tensor,
                pair: bool) -> Batch:
        """Derive keys, features and normalisation from gathered states (.., S, N, 3) and actions.

        `pair` means a transition batch (states (B, 2, N, 3), action (B, 2, 4)); otherwise
        sequences (states (B, k+1, N, 3), action (B, k, 2, 4)).
        """
        active = action[..., 0] > 0.5
        index = action[..., 1].long()
        delta = action[..., 2:]
        s_t = states[:, 0] if pair else states[:, :-1]
        out: Batch = {}
        if "displacement" in self.features:
            out["displacement"] = states[:, 1] - states[:, 0] if pair else torch.diff(states, dim=1)
        target = None
        if "target" in self.features or "phi" in self.features:
            target = F.grasp_targets(s_t, index, delta, active, z=self.target_z)
        nz = self.normalizer
        if nz is not None:
            scale, shift = _affine(nz, states)
            # our own fresh buffer: normalise in place, one pass (x * 1/std - mean/std)
            torch.addcmul(shift, states, scale, out=states)
            if target is not None:
                target = nz.apply("state", target) * active[..., None]
            if "displacement" in out:
                out["displacement"] = nz.apply("displacement", out["displacement"])
            delta = nz.apply("delta", delta) * active[..., None]
        if pair:
            out["state"], out["next_state"] = states[:, 0], states[:, 1]
        else:
            out["states"] = states
        out.update(action=action, active=active, index=index, delta=delta)
        if "target" in self.features:
            out["target"] = target
        if "phi" in self.features:
            n = states.shape[-2]
            buf = (_empty((*index.shape[:-1], n, F.PHI_DIM), target.dtype, target.device)
                   if target.device.type == "cpu" and not target.requires_grad else None)
            out["phi"] = F.phi(target, index, active, n_segments=n, tau=self.tau, out=buf)
        out["episode_id"], out["step"], out["dataset"] = first[:, 0], first[:, 1], first[:, 2]
        return out


def _affine(nz: Normalizer, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(1/std, -mean/std) of the state field for x's dtype and device, computed once, spread
    to x's (N, 3): a (3,) operand broadcast over (..., N, 3) runs a 3-wide inner loop on CPU
    (the normalisation was 44 % of a phi + norm batch); (N, 3) runs one 3N-wide loop, same
    numbers."""
    cache = nz.__dict__.setdefault("_affine_cache", {})
    key = (str(x.device), x.dtype, tuple(x.shape[-2:]))
    if key not in cache:
        mean, std = nz._params("state", x)
        cache[key] = (torch.broadcast_to(1.0 / std, x.shape[-2:]).contiguous(),
                      torch.broadcast_to(-mean / std, x.shape[-2:]).contiguous())
    return cache[key]


def _starts(start: np.ndarray, counts: np.ndarray, stride: int = 1) -> np.ndarray:
    """For each episode e, start[e] + stride * (0..counts[e]-1), concatenated (vectorised)."""
    counts = np.maximum(counts, 0)
    total = int(counts.sum())
    first = np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(start, counts) + stride * (np.arange(total, dtype=np.int64) - first)


def _padded_rows(rows: torch.Tensor, lengths: torch.Tensor, k: int
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(state rows (B, k+1), transition rows (B, k), mask (B, k)) of k-transition sequences
    from `rows` with `lengths` <= k valid transitions each: rows past the end repeat the last
    valid one, `mask` marks the valid transitions."""
    t = torch.arange(k + 1, device=rows.device)
    srows = rows[:, None] + torch.minimum(t[None, :], lengths[:, None])
    mask = t[None, :k] < lengths[:, None]
    arows = rows[:, None] + torch.minimum(t[None, :k], (lengths[:, None] - 1).clamp(min=0))
    return srows, arows, mask


def _gather_padded(cols: TorchColumns, srows: torch.Tensor, arows: torch.Tensor,
                   mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """States and actions at the rows of `_padded_rows`: states past the end repeat the last
    valid state; actions past the end are 0."""
    b, k = mask.shape
    states = _take(cols.states, srows.reshape(-1)).view(b, k + 1, *cols.states.shape[1:])
    action = _take(cols.action, arows.reshape(-1)).view(b, k, 2, 4)
    action.mul_(mask[..., None, None].to(action.dtype))
    return states, action


class TransitionDataset(_ColumnDataset):
    """(s_t, u_t, s_t+1) of every transition of the selected episodes."""

    def _build_tables(self, start: np.ndarray, n_trans: np.ndarray) -> dict[str, np.ndarray]:
        return {"start": _starts(start, n_trans)}

    def gather(self, pos: torch.Tensor, cols: TorchColumns, tables: dict[str, torch.Tensor]
               ) -> Batch:
        rows = tables["start"].index_select(0, pos.to(tables["start"].device))
        pairs, _ = cols.windows(1)
        states = _take(pairs, rows)  # (B, 2, N, 3): s_t and s_t+1 are adjacent rows
        action = _take(cols.action, rows)
        first = _take(cols.meta, rows)
        out = self._finish(states, action, first, pair=True)
        if self.extra_columns:
            out.update(self._extra_runs(cols, rows, None))
        return out


class WindowDataset(_ColumnDataset):
    """Every run of k consecutive transitions inside one episode (never across a boundary).

    `stride` spaces the window starts; `pad=True` also yields one window for each episode
    shorter than k, padded, with `mask` marking the valid transitions.
    """

    def __init__(self, paths: PathsLike, k: int, *, pad: bool = False, stride: int = 1,
                 **kwargs: Any) -> None:
        if k < 1 or stride < 1:
            raise DloDataError(f"window length k and stride must be >= 1 (k={k}, stride={stride})")
        self.k, self.pad, self.stride = int(k), bool(pad), int(stride)
        super().__init__(paths, **kwargs)

    def _build_tables(self, start: np.ndarray, n_trans: np.ndarray) -> dict[str, np.ndarray]:
        k = self.k
        full = np.where(n_trans >= k, (n_trans - k) // self.stride + 1, 0)
        short = (n_trans < k) & self.pad
        counts = full + short
        starts = _starts(start, counts, self.stride)
        lengths = np.repeat(np.where(n_trans >= k, k, n_trans), counts).astype(np.int64)
        return {"start": starts, "length": lengths}

    def gather(self, pos: torch.Tensor, cols: TorchColumns, tables: dict[str, torch.Tensor]
               ) -> Batch:
        pos = pos.to(tables["start"].device)
        rows = tables["start"].index_select(0, pos)
        k = self.k
        extra: Batch = {}
        if self.pad and bool((tables["length"].index_select(0, pos) < k).any()):
            lengths = tables["length"].index_select(0, pos)
            srows, arows, mask = _padded_rows(rows, lengths, k)
            states, action = _gather_padded(cols, srows, arows, mask)
            if self.extra_columns:
                extra = self._extra_padded(cols, srows, arows, mask)
        else:
            s_win, a_win = cols.windows(k)
            states, action = _take(s_win, rows), _take(a_win, rows)
            mask = torch.ones((rows.shape[0], k), dtype=torch.bool, device=rows.device)
            if self.extra_columns:
                extra = self._extra_runs(cols, rows, k)
        out = self._finish(states, action, _take(cols.meta, rows), pair=False)
        out["mask"] = mask
        out.update(extra)
        return out


class EpisodeDataset(_ColumnDataset):
    """Whole episodes; a batch is padded to its longest episode (see `mask`, `length`)."""

    def _build_tables(self, start: np.ndarray, n_trans: np.ndarray) -> dict[str, np.ndarray]:
        return {"start": start.astype(np.int64), "length": n_trans.astype(np.int64)}

    def gather(self, pos: torch.Tensor, cols: TorchColumns, tables: dict[str, torch.Tensor]
               ) -> Batch:
        pos = pos.to(tables["start"].device)
        rows = tables["start"].index_select(0, pos)
        lengths = tables["length"].index_select(0, pos)
        k = int(lengths.max()) if lengths.numel() else 0
        srows, arows, mask = _padded_rows(rows, lengths, k)
        states, action = _gather_padded(cols, srows, arows, mask)
        out = self._finish(states, action, _take(cols.meta, rows), pair=False)
        out["mask"], out["length"] = mask, lengths.clone()
        if self.extra_columns:
            out.update(self._extra_padded(cols, srows, arows, mask))
        return out
