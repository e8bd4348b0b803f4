"""Release rows without nulls: every column holds a value on every row, plus `has_action`.

The store leaves the action scalars (and the per-transition diagnostics) null on an episode's
last row, and columns that do not apply (perception for sim, settle time for real) null too.
PyTorch's `default_collate` refuses `None`, so `load_dataset(REL).with_format("torch")` in a
`DataLoader` would fail on the first such row. A release therefore writes its rows with:

- `has_action` (bool): True on every row that starts a transition, False on each episode's last
  row. It is the explicit "this row has no action" flag; `dlo-data validate` reads it in place
  of the nulls when the column is there.
- action scalars on the last row: `*_active` False and `*_index` 0 (an idle hand, as anywhere
  else); vectors were already zeros.
- not-applicable floats (`settle_time`, `max_motion`, `*_target_error`, `perception_quality`):
  NaN; not-applicable booleans (`settle_timed_out`): False; `perception_status`: "" (no verdict).

The values themselves are unchanged: the store readers already read a null float as NaN and a
null flag or index as False / 0, so `open_dataset(REL)` sees the same arrays as before.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

HAS_ACTION = "has_action"
HAS_ACTION_DESCRIPTION = ("True when this row starts a transition (holds an action u_t); False "
                          "on each episode's last row, whose action columns are idle fillers.")
NO_VERDICT = ""  # perception_status of a row without a perception verdict (sim)


def _fill(col: pa.ChunkedArray) -> pa.ChunkedArray:
    t = col.type
    if not col.null_count:
        return col
    if pa.types.is_fixed_size_list(t):
        n = t.list_size
        zeros = pa.FixedSizeListArray.from_arrays(
            pa.array(np.zeros(len(col) * n), type=t.value_type), n)
        return pa.chunked_array([pc.if_else(pc.is_valid(col.combine_chunks()),
                                            col.combine_chunks(), zeros)])
    if pa.types.is_floating(t):
        fill: Any = float("nan")
    elif pa.types.is_boolean(t):
        fill = False
    elif pa.types.is_integer(t):
        fill = 0
    elif pa.types.is_string(t):
        fill = NO_VERDICT
    else:  # pragma: no cover - the schema has no other types
        raise TypeError(f"no fill value for {t}")
    return pc.fill_null(col, pa.scalar(fill, type=t))


def release_table(table: pa.Table, new_ids: np.ndarray, rows: np.ndarray) -> pa.Table:
    """Whole episodes' schema rows (`rows[k]` rows of episode k, in order) as the release
    stores them: renumbered to `new_ids`, no nulls, `has_action` appended; column by column
    over the whole table, never row by row."""
    n = table.num_rows
    ends = np.cumsum(np.asarray(rows, dtype=np.int64))
    if n != (int(ends[-1]) if len(ends) else 0):
        raise ValueError(f"{n} rows, but the episodes hold {int(ends[-1]) if len(ends) else 0}")
    has = np.ones(n, dtype=bool)
    has[ends - 1] = False
    cols, fields = [], []
    for i, f in enumerate(table.schema):
        if f.name == "episode_id":
            col = pa.chunked_array([pa.array(np.repeat(np.asarray(new_ids, dtype=np.int64),
                                                       rows), type=f.type)])
        else:
            col = _fill(table.column(i))
        cols.append(col)
        fields.append(f)
    cols.append(pa.chunked_array([pa.array(has)]))
    fields.append(pa.field(HAS_ACTION, pa.bool_(), nullable=False))
    return pa.Table.from_arrays(cols, schema=pa.schema(fields, metadata=table.schema.metadata))
