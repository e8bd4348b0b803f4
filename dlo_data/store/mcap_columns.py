"""`/rope/columns`: the MCAP twin's typed carrier for the schema's optional columns.

`/rope/state` and `/rope/action` hold the step and transition columns of a Parquet row; every
other column of the schema in use (scopes "diagnostic" and "quality": `settle_time`, the
release and settled positions, `perception_quality`, ... and any column a test or a newer
schema adds) rides in one `dlo_data.RopeColumns` message per state, built from the schema
alone, so a column added with its schema entry and its codec line (dlo_data/store/__init__.py)
is carried with no code here:

    message RopeColumns {          // dlo_data/rope_columns.proto, in every file's schema record
      int64 episode_id = 1;
      int64 step = 2;
      optional float settle_time = 3;      // a scalar: proto3 optional, absent where null
      ...
      repeated float left_release_pos = 6; // a vector: packed, its flattened values
      ...
    }

Field numbers are 3, 4, ... in schema order; types from the schema entry (float32 -> float,
float64 -> double, int16/int32 -> int32, int64 -> int64, bool -> bool, string -> string).
A scalar is absent exactly where the Parquet value is null (an episode's last row for a
diagnostic, not applicable, a record without it); a vector is written as the Parquet row
stores it (zeros where not applicable: those columns have no nulls). Each file carries the
descriptor it was written with (the MCAP protobuf profile), so the official `mcap` reader and
`mcap_protobuf`, or any protobuf library, decode it from the file alone, and a file written
under an older schema simply has fewer fields.

The values come from the Arrow table the Parquet shard is written from (`write_mcap_shard(...,
table=)`), so the twin and the Parquet file agree by construction; `column_disagreements`
reads them back (official reader) and compares them with the Parquet rows. The JSON twin
(`encoding="json"`, and files written before this topic) has no `/rope/columns`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dlo_data.errors import DatasetCorruptError
from dlo_data.schema import FieldSpec, TransitionSchema, current_schema
from dlo_data.store import proto_columns as P

TOPIC = "/rope/columns"
MESSAGE = "dlo_data.RopeColumns"
PROTO_FILE = "dlo_data/rope_columns.proto"
SCOPES = ("diagnostic", "quality")  # the columns /rope/state and /rope/action do not hold
FIRST_FIELD = 3  # after episode_id = 1, step = 2

# schema type -> (descriptor type, .proto name, wire type, little-endian fixed width or None)
_TYPES: dict[str, tuple[int, str, int, str | None]] = {
    "float32": (2, "float", P.I32, "<f4"),
    "float64": (1, "double", P.I64, "<f8"),
    "int16": (5, "int32", P.VARINT, None),
    "int32": (5, "int32", P.VARINT, None),
    "int64": (3, "int64", P.VARINT, None),
    "bool": (8, "bool", P.VARINT, "u1"),
    "string": (9, "string", P.LEN, None),
}


_NP_OF = {2: np.float32, 1: np.float64, 8: np.bool_}  # descriptor type -> numpy, else int64


def carried(schema: TransitionSchema | None = None) -> tuple[FieldSpec, ...]:
    """The schema's columns `/rope/columns` carries, in schema order."""
    schema = schema or current_schema()
    return tuple(f for f in schema.fields if f.scope in SCOPES)


def _key(specs: Sequence[FieldSpec]) -> tuple[tuple[str, str, tuple[int, ...]], ...]:
    return tuple((f.name, f.type, tuple(f.shape)) for f in specs)


@lru_cache(maxsize=8)
def _file(key: tuple[tuple[str, str, tuple[int, ...]], ...]) -> Any:
    """The FileDescriptorProto of `RopeColumns` for these (name, type, shape) columns."""
    from google.protobuf import descriptor_pb2

    fdp = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE, package="dlo_data",
                                             syntax="proto3")
    msg = fdp.message_type.add(name=MESSAGE.split(".")[1])
    for name, number in (("episode_id", 1), ("step", 2)):
        msg.field.add(name=name, number=number, type=3, label=1)
    for i, (name, type_, shape) in enumerate(key):
        if type_ not in _TYPES:
            raise ValueError(f"column {name!r} of type {type_}: no MCAP layout")
        if shape and type_ == "string":
            raise ValueError(f"column {name!r}: a vector of strings has no MCAP layout")
        f = msg.field.add(name=name, number=FIRST_FIELD + i, type=_TYPES[type_][0])
        if shape:
            f.label = f.LABEL_REPEATED  # proto3: packed
        else:  # proto3 optional: presence kept, as a synthetic oneof
            f.label = f.LABEL_OPTIONAL
            f.proto3_optional = True
            f.oneof_index = len(msg.oneof_decl)
            msg.oneof_decl.add(name=f"_{name}")
    return fdp


def descriptor_set(specs: Sequence[FieldSpec] | None = None) -> bytes:
    """The schema record's data: a FileDescriptorSet of `rope_columns.proto` (no imports)."""
    from google.protobuf import descriptor_pb2

    out = descriptor_pb2.FileDescriptorSet()
    out.file.append(_file(_key(carried() if specs is None else specs)))
    return out.SerializeToString()


def proto_text(specs: Sequence[FieldSpec] | None = None) -> str:
    """`rope_columns.proto` as text (for docs and for people writing their own readers)."""
    specs = carried() if specs is None else specs
    lines = ['syntax = "proto3";', "package dlo_data;", "", "message RopeColumns {",
             "  int64 episode_id = 1;", "  int64 step = 2;"]
    for i, f in enumerate(specs):
        kind = "repeated" if f.shape else "optional"
        unit = f"  // {f.unit}" if f.unit else ""
        lines.append(f"  {kind} {_TYPES[f.type][1]} {f.name} = {FIRST_FIELD + i};{unit}")
    return "\n".join([*lines, "}", ""])


def message_class(specs: Sequence[FieldSpec] | None = None) -> Any:
    """The `RopeColumns` class of these columns (default: the schema in use)."""
    from dlo_data.store.proto_schemas import message_class as from_set

    return from_set(MESSAGE, descriptor_set(specs))


# -- the values, from the Arrow table the Parquet shard is written from ----------------------
@dataclass
class Values:
    """One column over n rows: `values` (n, *shape) (zeros where absent) and `present` (n,)
    (always True for a vector); strings as a list of bytes (b"" where absent)."""

    values: np.ndarray | list[bytes]
    present: np.ndarray


def table_values(table: pa.Table, specs: Sequence[FieldSpec]) -> dict[str, Values]:
    """Each carried column of `table` as the Parquet rows hold it; a column the table lacks
    (older shards) is absent in every row (a vector: zeros)."""
    from dlo_data.store.arrow_table import fixed_list_view, scalar_view

    n = table.num_rows
    out: dict[str, Values] = {}
    for f in specs:
        if f.name not in table.column_names:  # absent: null scalars, zero vectors
            present = np.full(n, bool(f.shape))
            out[f.name] = (Values([b""] * n, present) if f.type == "string" else
                           Values(np.zeros((n, *f.shape), _dtype(f)), present))
            continue
        col = table.column(f.name)
        if f.shape:
            out[f.name] = Values(fixed_list_view(col, tuple(f.shape)), np.ones(n, bool))
            continue
        present = col.is_valid().to_numpy(zero_copy_only=False)
        if f.type == "string":
            out[f.name] = Values([(v or "").encode() for v in col.to_pylist()], present)
        else:
            out[f.name] = Values(scalar_view(col), present)
    return out


def _dtype(f: FieldSpec) -> Any:
    fixed = _TYPES[f.type][3]
    return np.dtype(fixed) if fixed is not None else np.int64


# -- a batch at once, as byte columns --------------------------------------------------------
def encode(episode: np.ndarray, step: np.ndarray, values: dict[str, Values],
           specs: Sequence[FieldSpec]) -> P.Msg:
    """The `RopeColumns` message of every row, as protobuf byte columns (`proto_columns`):
    fields in number order, a scalar only where present, a vector always (packed).

    Few segments, as `proto_columns.assemble`'s cost grows with them: neighbouring
    fixed-width fields (floats, doubles, bools and vectors of them) present in the same rows
    are one record block, and a scalar absent in every row of the batch writes nothing."""
    n = len(step)
    msg: P.Msg = [P.const(P.tag(1, P.VARINT)), P.varint(episode),
                  P.const(P.tag(2, P.VARINT)), P.varint(step)]
    pieces: list[bytes | np.ndarray] = []  # the fixed-width fields of one presence
    mask: list[np.ndarray | None] = [None]  # their presence (None: every row)

    def flush() -> None:
        if pieces:
            block = [P.block(P.record(n, pieces))]
            msg.extend(block if mask[0] is None else P.only(block, mask[0]))
            pieces.clear()

    def fixed(present: np.ndarray | None, parts: list[bytes | np.ndarray]) -> None:
        same = (present is None and mask[0] is None) or (
            present is not None and mask[0] is not None and np.array_equal(present, mask[0]))
        if not same:
            flush()
            mask[0] = present
        pieces.extend(parts)

    for i, f in enumerate(specs):
        number = FIRST_FIELD + i
        _, _, wire, width = _TYPES[f.type]
        v = values[f.name]
        if not f.shape and not v.present.any():
            continue  # absent in every row: nothing to write
        if f.type == "string":
            flush()
            texts: Sequence[bytes] = list(v.values)
            msg += P.only([P.const(P.tag(number, P.LEN)), P.texts(texts)], v.present)
            continue
        arr = np.asarray(v.values)
        if f.shape:
            flat = arr.reshape(n, -1)
            if width is not None:  # packed fixed-width values
                size = flat.shape[1] * np.dtype(width).itemsize
                fixed(None, [P.tag(number, P.LEN) + P._varint_bytes(size),
                             *(flat[:, j].astype(width) for j in range(flat.shape[1]))])
            else:  # packed varints
                flush()
                msg += P.field(number, [P.varint(flat[:, j]) for j in range(flat.shape[1])], n)
        elif width is not None:
            present = None if v.present.all() else v.present
            fixed(present, [P.tag(number, wire), arr.astype(width, copy=False)])
        else:
            flush()
            msg += P.only([P.const(P.tag(number, P.VARINT)), P.varint(arr)], v.present)
    flush()
    return msg


# -- one state at a time, with the official classes ------------------------------------------
def reference_messages(table: pa.Table, specs: Sequence[FieldSpec] | None = None
                       ) -> Iterator[Any]:
    """The `RopeColumns` message of every row of `table`, built field by field from
    pyarrow's own values (`as_py`) with the protobuf class: the definition of the content,
    which the byte columns of `encode` are held to (tests/test_mcap_proto.py)."""
    specs = carried() if specs is None else specs
    cls = message_class(specs)
    cols = {f.name: table.column(f.name).to_pylist() if f.name in table.column_names
            else [None] * table.num_rows for f in specs}
    ids = table.column("episode_id").to_pylist()
    steps = table.column("step").to_pylist()
    for r in range(table.num_rows):
        m = cls(episode_id=ids[r], step=steps[r])
        for f in specs:
            v = cols[f.name][r]
            if f.shape:
                getattr(m, f.name).extend(
                    np.zeros(int(np.prod(f.shape))).tolist() if v is None
                    else np.asarray(v).reshape(-1).tolist())
            elif v is not None:
                setattr(m, f.name, v)
        yield m


# -- reading back ------------------------------------------------------------------------------
@dataclass
class Read:
    """`/rope/columns` of a file, decoded with the classes built from the file's own schema:
    per message its episode and step, and per field (the file's, by name) `Values`."""

    episode: np.ndarray
    step: np.ndarray
    columns: dict[str, Values]


def read_columns(path: str | Path) -> Read | None:
    """`/rope/columns` of an MCAP file, decoded with the protobuf classes its own schema
    record describes; None when the file has no such topic (a JSON twin, a file written
    before the topic). The messages are found through each chunk's message index (a scan of
    the chunk where it has none), chunks CRC-checked (`mcap_file`): the official reader's
    record-by-record parse costs 4 x more (the tests read the topic with it).
    DatasetCorruptError for a file that cannot be read."""
    try:
        return _read_columns(path)
    except Exception as exc:  # any decode failure deep in mcap/zstd/protobuf: a corrupt file
        raise DatasetCorruptError(f"unreadable MCAP file ({exc!r})", file=str(path)) from exc


def _read_columns(path: str | Path) -> Read | None:
    raw = _raw_messages(path)
    return None if raw is None else _decode(*raw)


@dataclass
class Gathered:
    """`/rope/columns` gathered by a pass that reads the file's chunks anyway
    (`mcap_shard.iter_mcap_state_batches(..., columns=)`), so `column_disagreements` need not
    decompress them again: the schema (name, data) and the messages' bytes in file order.
    `complete` only once that pass has read every chunk."""

    schema_name: str = ""
    schema_data: bytes = b""
    raw: list[bytes] = field(default_factory=list)
    complete: bool = False


def _raw_messages(path: str | Path) -> tuple[str, bytes, list[bytes]] | None:
    """The file's `/rope/columns` schema (name, data) and its messages' bytes in file order,
    found through each chunk's message index (chunks CRC-checked); None without the topic."""
    from mcap.reader import make_reader

    from dlo_data.store.mcap_file import chunk_messages, indexed_messages, iter_indexed_chunks

    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        ch = next((c for c in (summary.channels.values() if summary else ())
                   if c.topic == TOPIC), None)
        if summary is None or ch is None or ch.message_encoding != "protobuf":
            return None
        schema = summary.schemas[ch.schema_id]
        raw: list[bytes] = []
        if summary.chunk_indexes:
            for ci, data in iter_indexed_chunks(fh, summary):
                found = indexed_messages(fh, ci, data, ch.id)
                raw += (found[1] if found is not None else
                        [m for _c, _t, m in chunk_messages(data, {ch.id})])
        else:
            raw = [m.data for _s, _c, m in reader.iter_messages(topics=[TOPIC],
                                                                log_time_order=False)]
    return schema.name, schema.data, raw


def _decode(schema_name: str, schema_data: bytes, raw: list[bytes]) -> Read:
    from dlo_data.store.proto_schemas import message_class as from_set

    cls = from_set(schema_name, schema_data)
    msgs = [cls.FromString(m) for m in raw]
    n = len(msgs)
    out: dict[str, Values] = {}
    for fd in cls.DESCRIPTOR.fields:
        if fd.name in ("episode_id", "step"):
            continue
        vals = [getattr(m, fd.name) for m in msgs]
        arr: np.ndarray
        if fd.is_repeated:  # (n, size) when every message has the same size, else ragged
            lens = np.fromiter(map(len, vals), np.int64, n)
            if n and (lens == lens[0]).all() and fd.type != 9:
                flat: np.ndarray = np.fromiter(chain.from_iterable(vals),
                                               _NP_OF.get(fd.type, np.int64), int(lens.sum()))
                arr = flat.reshape(n, int(lens[0]))
            else:
                arr = np.empty(n, dtype=object)
                arr[:] = [list(v) for v in vals]
            out[fd.name] = Values(arr, np.ones(n, bool))
        else:
            present = np.fromiter((m.HasField(fd.name) for m in msgs), bool, n)
            out[fd.name] = Values([v.encode() for v in vals] if fd.type == 9 else
                                  np.array(vals), present)
    return Read(np.fromiter((m.episode_id for m in msgs), np.int64, n),
                np.fromiter((m.step for m in msgs), np.int64, n), out)


_SAME_BATCH = 8192  # rows re-encoded at a time by `_same_bytes`


def _same_bytes(schema_data: bytes, raw: list[bytes], table: pa.Table) -> bool:
    """True when the messages are, byte for byte and in order, what `encode` makes of
    `table`'s rows under the schema in use (the file's descriptor being that schema's): then
    they hold exactly the Parquet values, with no message decoded. This is the writer's
    own encoding, whose bytes are canonical per row (fields in number order, a scalar only
    where present, every vector; batch boundaries change nothing), so any file this code
    writes from these rows passes here; anything else (another writer, an older schema,
    a real difference) returns False and is decoded value by value."""
    from dlo_data.store.arrow_table import scalar_view

    n = table.num_rows
    if len(raw) != n or "episode_id" not in table.column_names or "step" not in \
            table.column_names:
        return False
    specs = carried()
    if schema_data != descriptor_set(specs):
        return False
    lens = np.fromiter(map(len, raw), np.int64, n)
    got = b"".join(raw)
    eid = scalar_view(table.column("episode_id")).astype(np.int64)
    step = scalar_view(table.column("step")).astype(np.int64)
    at = 0
    for a in range(0, n, _SAME_BATCH):
        b = min(n, a + _SAME_BATCH)
        part = table.slice(a, b - a)
        flat, sizes = P.assemble([encode(eid[a:b], step[a:b], table_values(part, specs),
                                         specs)], b - a)
        if not np.array_equal(sizes[:, 0], lens[a:b]) or \
                got[at:at + len(flat)] != flat:
            return False
        at += len(flat)
    return at == len(got)


def column_disagreements(path: str | Path, table: pa.Table, *, limit: int = 20,
                         gathered: Gathered | None = None
                         ) -> list[tuple[str, int | None, int | None]]:
    """(reason, episode, step) where the MCAP file's `/rope/columns` and the Parquet rows of
    `table` (episode_id, step and the carried columns it has) differ: a state with no
    message, a value present on one side only, a different value (floats bit-exact, NaN
    equal to NaN), a column with values in Parquet that the file does not carry. Nothing for
    a file without the topic (JSON twins, files written before it). At most `limit`.

    The messages are first compared, as bytes, with the re-encoded Parquet rows
    (`_same_bytes`: ~5x cheaper than decoding them); only where that fails are they decoded
    and compared value by value to name what differs. `gathered` (complete): the messages
    as a pass over the same file already read them."""
    try:
        raw = ((gathered.schema_name, gathered.schema_data, gathered.raw)
               if gathered is not None and gathered.complete else _raw_messages(path))
    except Exception as exc:  # any read failure deep in mcap/zstd: a corrupt file
        raise DatasetCorruptError(f"unreadable MCAP file ({exc!r})", file=str(path)) from exc
    if raw is None or _same_bytes(raw[1], raw[2], table):
        return []
    try:
        got = _decode(*raw)
    except Exception as exc:  # a message protobuf cannot decode: a corrupt file
        raise DatasetCorruptError(f"unreadable MCAP file ({exc!r})", file=str(path)) from exc
    from dlo_data.store.arrow_table import scalar_view

    out: list[tuple[str, int | None, int | None]] = []
    eid = scalar_view(table.column("episode_id")).astype(np.int64)
    step = scalar_view(table.column("step")).astype(np.int64)
    where = {(e, s): i for i, (e, s) in enumerate(zip(got.episode.tolist(), got.step.tolist()))}
    rows = np.array([where.get(k, -1) for k in zip(eid.tolist(), step.tolist())], np.int64)
    for i in np.flatnonzero(rows < 0)[:limit].tolist():
        out.append((f"state has no {TOPIC} message", int(eid[i]), int(step[i])))
    if len(got.episode) != len(eid):
        out.append((f"{len(got.episode)} {TOPIC} messages, {len(eid)} Parquet rows", None, None))
    have = rows >= 0
    specs = [f for f in carried() if f.name in table.column_names]
    want = table_values(table, specs)
    for f in specs:
        w = want[f.name]
        g = got.columns.get(f.name)
        if g is None:
            if w.present.any() and (not f.shape or np.asarray(w.values).any()):
                out.append((f"column {f.name!r} is not in {TOPIC}", None, None))
            continue
        at = rows[have]
        same = g.present[at] == w.present[have]
        gv, wv = _take(g.values, at), _take(w.values, np.flatnonzero(have))
        both = same & w.present[have]
        same[both] = _equal(gv, wv, f)[both]
        for i in np.flatnonzero(~same)[:limit].tolist():
            r = int(np.flatnonzero(have)[i])
            out.append((f"column {f.name!r} differs from the Parquet shard",
                        int(eid[r]), int(step[r])))
    return out[:limit]


def _take(values: np.ndarray | list[bytes], at: np.ndarray) -> np.ndarray | list[bytes]:
    if isinstance(values, list):
        return [values[i] for i in at.tolist()]
    return np.asarray(values)[at]


def _equal(a: np.ndarray | list[bytes], b: np.ndarray | list[bytes], f: FieldSpec
           ) -> np.ndarray:
    """Row by row: the same value (strings as bytes, numbers as the schema's dtype, bit for
    bit, NaN equal to NaN; a vector of another length differs)."""
    if f.type == "string":
        return np.array([x == y for x, y in zip(a, b)], bool)
    a, b = np.asarray(a), np.asarray(b)
    n = len(b)
    if not n:
        return np.zeros(0, bool)
    if a.dtype == object or a.reshape(n, -1).shape != b.reshape(n, -1).shape:
        return np.zeros(n, bool)  # vectors of other lengths
    dt = _dtype(f)
    x, y = a.reshape(n, -1).astype(dt), b.reshape(n, -1).astype(dt)
    eq = x == y
    if np.dtype(dt).kind == "f":
        eq |= np.isnan(x) & np.isnan(y)
    return eq.all(axis=1)
