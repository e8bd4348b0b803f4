"""The row codec: episode records <-> Arrow tables in the schema's one-row-per-step layout.

Every writer encodes with `records_to_table` and every reader decodes with `decode_rows`,
`actions_of`, `diagnostics_of` or `table_to_record`, so the layout (column names derived from
`schemas/transition-v1.json` by scope, hands in `schema.HANDS` order) is written down once.

Row t of an episode holds state s_t and, for t < T, the action u_t and the diagnostics of the
transition t -> t+1; on the last row those scalar columns are null and vectors are zeros.
Fixed shapes are flat fixed_size_list columns, so the reader gets zero-copy numpy views of the
state buffer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from dlo_data.records import DIAGNOSTIC_SHAPES, QUALITY_FIELDS, EpisodeRecord
from dlo_data.schema import HANDS, FieldSpec, TransitionSchema, current_schema

_NP_DTYPES = {
    "int64": np.int64,
    "int32": np.int32,
    "int16": np.int16,
    "float32": np.float32,
    "float64": np.float64,
    "bool": np.bool_,
}


def _fixed_list(values: np.ndarray, spec: FieldSpec) -> pa.Array:
    """Flat fixed_size_list column without a validity bitmap.

    Rows that carry no value (an episode's last row) hold zeros; whether a row has an action is
    told by the nullable scalar columns. Nulls inside fixed_size_list columns written by pyarrow
    26 are unreadable by older pyarrow ("Expected all lists to be of size=2"), so none are written.
    """
    flat: np.ndarray = np.ascontiguousarray(values, dtype=_NP_DTYPES[spec.type]).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), spec.size)


def _column(values: np.ndarray, spec: FieldSpec, null_mask: np.ndarray | None) -> pa.Array:
    if spec.shape:
        return _fixed_list(values, spec)
    if spec.type == "string":
        return pa.array(list(values), type=pa.string(), mask=null_mask)
    return pa.array(np.asarray(values, dtype=_NP_DTYPES[spec.type]), mask=null_mask)


def _pad_transition(arr: np.ndarray, rows: int) -> np.ndarray:
    """(T, ...) -> (T+1, ...) with a zero last row (masked as null)."""
    pad = np.zeros((rows - arr.shape[0], *arr.shape[1:]), dtype=arr.dtype)
    return np.concatenate([arr, pad], axis=0)


def records_to_table(
    records: Sequence[EpisodeRecord], schema: TransitionSchema | None = None
) -> pa.Table:
    """Concatenate whole episodes into one Arrow table (one row per step)."""
    schema = schema or current_schema()
    cols: dict[str, list[np.ndarray]] = {name: [] for name in schema.names}
    masks: dict[str, list[np.ndarray]] = {name: [] for name in schema.names}
    for rec in records:
        rows = rec.states.shape[0]
        t = rows - 1
        last_null = np.zeros(rows, dtype=bool)
        last_null[-1] = True
        none = np.zeros(rows, dtype=bool)
        all_null = np.ones(rows, dtype=bool)
        per_step: dict[str, np.ndarray] = {
            "episode_id": np.full(rows, rec.episode_id, dtype=np.int64),
            "step": np.arange(rows, dtype=np.int32),
            "source": np.array([rec.source] * rows, dtype=object),
            "rope_id": np.array([rec.rope_id] * rows, dtype=object),
            "recipe_id": np.array([rec.recipe_id] * rows, dtype=object),
            "timestamp": rec.timestamps_or_default(),
            "state": rec.states.reshape(rows, -1),
        }
        for name, v in per_step.items():
            cols[name].append(v)
            masks[name].append(none)
        for h, hand in enumerate(HANDS):
            for name, v in (
                (f"{hand}_active", rec.active[:, h]),
                (f"{hand}_index", rec.index[:, h]),
                (f"{hand}_delta", rec.delta[:, h]),
            ):
                cols[name].append(_pad_transition(np.asarray(v), rows))
                masks[name].append(last_null)
        for name, shape in DIAGNOSTIC_SHAPES.items():
            if name not in cols:
                continue
            spec = schema.field(name)
            if name in rec.diagnostics:
                v = np.asarray(rec.diagnostics[name], dtype=_NP_DTYPES[spec.type])
                v = v.reshape(t, *shape)
                # NaN marks "not applicable" (an idle hand): null scalars, zero vectors.
                nan = np.isnan(v).reshape(t, -1).any(axis=1) if v.dtype.kind == "f" else (
                    np.zeros(t, dtype=bool))
                v = np.where(np.isnan(v), 0, v) if v.dtype.kind == "f" else v
                cols[name].append(_pad_transition(v, rows))
                masks[name].append(last_null | np.r_[nan, False])
            else:
                cols[name].append(np.zeros((rows, *shape), dtype=_NP_DTYPES[spec.type]))
                masks[name].append(all_null)
        for name in QUALITY_FIELDS:
            if name not in cols:
                continue
            if name in rec.quality:
                v = np.asarray(rec.quality[name])
                cols[name].append(v.astype(object) if v.dtype.kind in "US" else v)
                masks[name].append(none)
            else:
                fill = np.array([None] * rows, dtype=object) if name.endswith("status") else (
                    np.zeros(rows, dtype=np.float32)
                )
                cols[name].append(fill)
                masks[name].append(all_null)
    arrays = []
    for spec in schema.fields:
        values = np.concatenate(cols[spec.name], axis=0)
        mask = np.concatenate(masks[spec.name], axis=0)
        arrays.append(_column(values, spec, mask if mask.any() else None))
    return pa.Table.from_arrays(arrays, schema=schema.arrow())


def fixed_list_view(column: pa.ChunkedArray | pa.Array, shape: tuple[int, ...]) -> np.ndarray:
    """Zero-copy numpy view of a fixed_size_list column (one chunk), reshaped per row.

    Null rows keep their (zeroed) child slots, so the view has one entry per row. Bools are
    bit-packed in Arrow, so a bool vector is a (small) copy, one byte per value.
    """
    if isinstance(column, pa.ChunkedArray):
        arr = column.chunk(0) if column.num_chunks == 1 else column.combine_chunks()
    else:
        arr = column
    size = arr.type.list_size
    values = arr.values.slice(arr.offset * size, len(arr) * size)
    boolean = pa.types.is_boolean(values.type)
    if values.null_count:  # nullable columns (actions on last rows): small, copy with zeros
        flat = values.fill_null(False if boolean else 0).to_numpy(zero_copy_only=False)
    else:
        flat = values.to_numpy(zero_copy_only=not boolean)
    return flat.reshape(len(arr), *shape)


def scalar_view(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """Numpy array of a scalar column; nulls become zeros (use the validity where it matters)."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_boolean(arr.type):
        return arr.fill_null(False).to_numpy(zero_copy_only=False)
    if pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type):
        return np.asarray(arr.to_pylist(), dtype=object)
    if arr.null_count:
        arr = arr.fill_null(0)
    return arr.to_numpy(zero_copy_only=False)


def _columns_of(*scopes: str) -> tuple[str, ...]:
    return tuple(f.name for f in current_schema().fields if f.scope in scopes)


ACTION_COLUMNS = _columns_of("transition")  # left_active, left_index, left_delta, right_...
DIAGNOSTIC_COLUMNS = _columns_of("diagnostic", "quality")  # optional: may be absent or all null


_OPTIONAL: list = [None, ()]  # (the schema object, its optional columns), see below


def _optional_columns() -> tuple[str, ...]:
    """The diagnostic and quality columns of the schema in use, looked up again only when the
    schema object changes (not the import-time tuple: a column added to the schema is decoded
    with no second list to keep in step)."""
    schema = current_schema()
    if _OPTIONAL[0] is not schema:
        _OPTIONAL[:] = [schema, tuple(f.name for f in schema.fields
                                      if f.scope in ("diagnostic", "quality"))]
    return _OPTIONAL[1]


def column_layout(name: str) -> tuple[type, tuple[int, ...]]:
    """(numpy dtype, per-row shape) of schema column `name`, from its schema entry alone; the
    torch column cache lays an extra column out with it. Strings have no numeric layout."""
    spec = current_schema().field(name)
    if spec.type not in _NP_DTYPES:
        raise ValueError(f"column {name!r} is {spec.type}: no numeric array layout")
    return _NP_DTYPES[spec.type], spec.shape


def column_values(table: pa.Table, name: str) -> np.ndarray:
    """Schema column `name` of `table` as (rows, *shape) in its `column_layout`, as the reader
    hands it out: a null float scalar reads as NaN (not applicable), a vector's not-applicable
    rows as the zeros stored (`_fixed_list`), a null integer or bool as 0/False; a column the
    table lacks (older shards) is all NaN / 0."""
    dtype, shape = column_layout(name)
    rows = table.num_rows
    if name not in table.column_names:
        return np.full((rows, *shape), np.nan if np.dtype(dtype).kind == "f" else 0, dtype)
    c = table.column(name)
    out: np.ndarray
    if shape:
        out = fixed_list_view(c, shape).astype(dtype, copy=False)
    elif np.dtype(dtype).kind == "f":
        out = c.to_numpy(zero_copy_only=False).astype(dtype, copy=False)  # nulls: NaN
    else:
        out = scalar_view(c).astype(dtype, copy=False)
    return out


@dataclass
class RowArrays:
    """The columns every reader needs, as numpy: states a zero-copy view, one entry per row."""

    states: np.ndarray  # (rows, N, 3) float32
    episode_id: np.ndarray  # (rows,) int64
    step: np.ndarray  # (rows,) int32
    timestamp: np.ndarray  # (rows,) float64
    active: np.ndarray  # (rows, 2) bool; False on an episode's last row
    index: np.ndarray  # (rows, 2) int16
    delta: np.ndarray  # (rows, 2, 2) float32


def states_of(table: pa.Table, n_segments: int | None = None) -> np.ndarray:
    """(rows, N, 3) zero-copy view of the state column."""
    n = n_segments if n_segments is not None else current_schema().n_segments
    return fixed_list_view(table.column("state"), (n, 3))


def actions_of(table: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(active (rows, 2), index (rows, 2), delta (rows, 2, 2)), hands in `HANDS` order."""
    active = np.stack([scalar_view(table.column(f"{h}_active")) for h in HANDS], 1)
    index = np.stack([scalar_view(table.column(f"{h}_index")) for h in HANDS], 1)
    delta = np.stack([fixed_list_view(table.column(f"{h}_delta"), (2,)) for h in HANDS], 1)
    return active, index, delta


def decode_rows(table: pa.Table, n_segments: int | None = None) -> RowArrays:
    """Every row of `table` as arrays (raises KeyError for a missing column)."""
    active, index, delta = actions_of(table)
    return RowArrays(
        states=states_of(table, n_segments),
        episode_id=scalar_view(table.column("episode_id")),
        step=scalar_view(table.column("step")),
        timestamp=scalar_view(table.column("timestamp")),
        active=active, index=index, delta=delta,
    )


def diagnostics_of(table: pa.Table) -> dict[str, np.ndarray]:
    """The diagnostic and quality columns present with any value, one entry per row.

    A float null (not applicable, e.g. an idle hand) reads as NaN; absent or all-null columns
    are left out. Diagnostics belong to transitions (drop the last row), quality to states.
    """
    out: dict[str, np.ndarray] = {}
    for name in _optional_columns():
        if name not in table.column_names:
            continue
        c = table.column(name)
        if c.null_count == len(c):
            continue
        if pa.types.is_fixed_size_list(c.type):
            out[name] = fixed_list_view(c, (c.type.list_size,))
        elif pa.types.is_floating(c.type):
            out[name] = c.to_numpy(zero_copy_only=False).astype(np.float32)
        else:
            out[name] = scalar_view(c)
    return out


def table_to_record(table: pa.Table, episode_id: int | None = None, *,
                    n_segments: int | None = None) -> EpisodeRecord:
    """The rows of one episode back as a record (actions of the last row dropped).

    `episode_id` renumbers it (a release's new id); diagnostics and quality are not decoded.
    """
    rows = decode_rows(table, n_segments)
    t = table.num_rows - 1
    return EpisodeRecord(
        episode_id=int(rows.episode_id[0]) if episode_id is None else episode_id,
        states=rows.states, active=rows.active[:t], index=rows.index[:t], delta=rows.delta[:t],
        source=table.column("source")[0].as_py(), rope_id=table.column("rope_id")[0].as_py(),
        recipe_id=table.column("recipe_id")[0].as_py(), timestamps=rows.timestamp,
    )
