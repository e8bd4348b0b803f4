"""The transition schema, loaded from `schemas/transition-v<major>.json` (single source of truth).

Builds the Arrow schema used by every writer and reader and enforces the compatibility rule:
a reader accepts any minor version of its own major version (older minors lack optional columns)
and refuses a newer major version, naming the version it would need.

Adding a column (issue 32): what follows the schema by itself and what does not.

Derived from the schema entry alone: the Arrow schema of every shard, the column and type rules
of `dlo-data validate`, the footer's type check on every open (`store/shard_reader.py`), the
release's column conforming and null filling (`release/shards.py` `_conform`,
`release/rows.py`) and HF `Features` (`torch_data/hf.py` `hf_features`).

A diagnostic (scope "diagnostic", one value per transition) or quality (scope "quality", one
per state) column needs two places: its entry in `schemas/transition-v1.json` (nullable, with
a minor version bump: older shards lack it) and its name in `records.DIAGNOSTIC_SHAPES` (with
its per-row shape) or `records.QUALITY_FIELDS`. The writer (`store/arrow_table.py`
`records_to_table`) then writes it from `EpisodeRecord.diagnostics` / `.quality`, null where a
record lacks it, and readers get it in `Episode.diagnostics` (`arrow_table.diagnostics_of`).
The MCAP twin carries it in `/rope/columns` (generated from the schema); the torch loaders take it
with `columns=[name]` (how-to and test: `dlo_data/store/__init__.py`,
`tests/test_new_column.py`).

A step or transition column that readers hand out as arrays (as `state` and the per-hand
actions are) is still spelled out in each layer; it needs, beyond the schema entry:
1. `records.EpisodeRecord` (the field) and `checks.py` (its rules, if any);
2. `store/arrow_table.py`: `records_to_table` (the `per_step` dict, or the per-hand loop for
   transition columns), `RowArrays` and `decode_rows`, `table_to_record`;
3. `store/sources.py` `Block` and `store/reader.py` `Episode`, `Transitions`, `Windows`,
   `Dataset.arrays()`;
4. `torch_data/columns.py` `_FILES` and `_decode_into` (bump `CACHE_VERSION`), and the items
   of `torch_data/datasets.py`; `torch_data/hf.py` `hf_transition_batch` if HF batches carry it;
5. `store/mcap_shard.py` and `store/mcap_schemas.py` if Foxglove should show it (`validate`'s
   `_check_mcap` compares states only);
6. `store/statistics.py` if it is normalised (`dlo-data stats`, the loaders' normaliser).
Layers 2-4 are not yet derived from the schema for such columns (only diagnostic and quality
columns are, `store/arrow_table.py` `column_layout`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache

import pyarrow as pa

from dlo_data.errors import SchemaVersionError
from dlo_data.resources import resource_dir

SCHEMA_MAJOR = 1
N_SEGMENTS = 70
HANDS = ("left", "right")
FIELDS_KEY = "dlo_data.fields"  # Parquet file key: {column: {unit, shape, layout, frame}}

_SCALAR_TYPES = {
    "int64": pa.int64(),
    "int32": pa.int32(),
    "int16": pa.int16(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "bool": pa.bool_(),
    "string": pa.string(),
}


@dataclass(frozen=True)
class FieldSpec:
    """One column: name, element type, per-row shape, unit and when it may be null."""

    name: str
    type: str
    shape: tuple[int, ...]
    scope: str  # step: every row; transition/diagnostic: null on the last row; quality: optional
    unit: str | None
    description: str
    enum: tuple[str, ...] | None = None

    @property
    def size(self) -> int:
        n = 1
        for d in self.shape:
            n *= d
        return n

    @property
    def arrow_type(self) -> pa.DataType:
        scalar = _SCALAR_TYPES[self.type]
        # Fixed shapes are stored flat: zero-copy in pyarrow and fast in HF datasets
        # (docs/findings.md, 'State column layout').
        return pa.list_(scalar, self.size) if self.shape else scalar

    @property
    def nullable(self) -> bool:
        return self.scope != "step"

    @property
    def frame(self) -> str | None:
        """The frame of a position or displacement: every length vector is in the table frame
        (x, y on the support surface, z up from it)."""
        return "table" if self.unit == "m" and self.shape else None

    def facts(self) -> dict[str, object]:
        """Unit, shape, frame and storage of the column, for the Parquet field metadata."""
        out: dict[str, object] = {}
        if self.unit:
            out["unit"] = self.unit
        if self.shape:
            out["shape"] = list(self.shape)
            out["layout"] = (f"flat row-major, reshape to ({', '.join(map(str, self.shape))})"
                             + (": (point, xyz)" if self.shape == (N_SEGMENTS, 3) else ""))
        if self.frame:
            out["frame"] = self.frame
        return out

    def arrow_field(self) -> pa.Field:
        """The Arrow field, carrying `facts()` and the description as field metadata, so a
        pyarrow user sees that `state` is metres, flat (70, 3), table frame."""
        meta = {k: json.dumps(v) if isinstance(v, list) else str(v)
                for k, v in self.facts().items()}
        meta["description"] = self.description
        return pa.field(self.name, self.arrow_type, nullable=self.nullable, metadata=meta)


@dataclass(frozen=True)
class TransitionSchema:
    """A parsed schema file plus its Arrow schema."""

    version: str
    n_segments: int
    fields: tuple[FieldSpec, ...]

    @property
    def major(self) -> int:
        return int(self.version.split(".")[0])

    @property
    def minor(self) -> int:
        return int(self.version.split(".")[1])

    def field(self, name: str) -> FieldSpec:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    def arrow(self) -> pa.Schema:
        """The Arrow schema every shard is written with. Units, shapes and frames ride twice:
        per field (`unit`, `shape`, `frame`, `layout`, `description`, read by pyarrow) and as
        the file key `dlo_data.fields` (JSON {column: facts}), which readers that show only a
        Parquet file's key/value metadata (duckdb `parquet_kv_metadata`, polars
        `read_parquet_metadata`, pyarrow's `read_metadata` of the file) show too."""
        fields_doc = {f.name: f.facts() for f in self.fields if f.facts()}
        meta = {b"dlo_data.schema_version": self.version.encode(),
                FIELDS_KEY.encode(): json.dumps(fields_doc, separators=(",", ":")).encode()}
        return pa.schema([f.arrow_field() for f in self.fields], metadata=meta)


def _parse(doc: dict) -> TransitionSchema:
    fields = tuple(
        FieldSpec(
            name=f["name"],
            type=f["type"],
            shape=tuple(f.get("shape", ())),
            scope=f["scope"],
            unit=f.get("unit"),
            description=f["description"],
            enum=tuple(f["enum"]) if f.get("enum") else None,
        )
        for f in doc["fields"]
    )
    return TransitionSchema(version=doc["version"], n_segments=doc["n_segments"], fields=fields)


@cache
def load_schema(major: int = SCHEMA_MAJOR) -> TransitionSchema:
    """The schema of one major version, read from the shipped `schemas/` folder."""
    path = resource_dir("schemas") / f"transition-v{major}.json"
    if not path.exists():
        raise SchemaVersionError(f"no schema file for major version {major}", file=str(path))
    return _parse(json.loads(path.read_text()))


def current_schema() -> TransitionSchema:
    return load_schema(SCHEMA_MAJOR)


def check_readable(version: str, *, file: str | None = None) -> None:
    """Raise unless data written with schema `version` can be read by this installation."""
    try:
        major, minor = (int(x) for x in str(version).split(".")[:2])
    except ValueError as exc:
        raise SchemaVersionError(f"malformed schema version {version!r}", file=file) from exc
    ours = current_schema()
    if major > ours.major:
        raise SchemaVersionError(
            f"written with schema {version}, this dlo-data reads schema {ours.major}.x "
            f"(up to {ours.version}); install a dlo-data release that reads schema {major}.x",
            file=file,
        )
    if major < ours.major:
        raise SchemaVersionError(
            f"written with schema {version}, an older major version that this dlo-data "
            f"({ours.version}) no longer reads; use dlo-data 0.x to convert it",
            file=file,
        )
