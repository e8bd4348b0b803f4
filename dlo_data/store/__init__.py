"""The dataset on disk: Parquet + MCAP shards of whole episodes and one JSON manifest.

Writers commit shard by shard (temporary name, fsync, rename, manifest replaced atomically), so a
crash or kill leaves every committed episode readable and the run resumable. The writer owns its
commit policy and its manifest (`writer.py`); readers go through one path: `reader.open_dataset`
-> a block source (`sources.py`) -> `shard_reader.ShardReader` (footer CRC-32 and schema version
once per open, each row group's CRC-32 before it is decoded), and the manifest through
`manifest.Manifest` (splits, release, producer, source typed). Nothing outside this package
decodes dataset shards or reads `manifest.json` (tests/test_read_path.py).

Adding a column (tests/test_new_column.py does it, for a float32 and a bool vector column):
1. its entry in `schemas/transition-v1.json` (name, type, shape, scope, unit, description;
   nullable scopes only, with a minor version bump: older shards lack it);
2. one codec line: its per-row shape in `records.DIAGNOSTIC_SHAPES` (scope "diagnostic", one
   value per transition, carried in `EpisodeRecord.diagnostics`) or its name in
   `records.QUALITY_FIELDS` (scope "quality", one scalar per state, in `EpisodeRecord.quality`).
From these alone: the writer encodes it (`arrow_table.records_to_table`, null where a record
lacks it, a vector's not-applicable rows zeros), the footer type check, `dlo-data validate`'s
column rules, the reader's `Episode.diagnostics` (`arrow_table.diagnostics_of`), the torch
column cache (`ColumnStore(..., columns=[name])`, laid out by `arrow_table.column_layout`),
the loaders' items and batches (`TransitionDataset(..., columns=[name])` and the window and
episode datasets, `dlo_data/torch_data/datasets.py`: per transition for a diagnostic, per
state otherwise), the MCAP twin (`/rope/columns`, a `dlo_data.RopeColumns` message generated
from the schema with one typed field per diagnostic and quality column, written from the
Parquet shard's table, read back by the official `mcap` reader and `mcap_protobuf`, and
compared with the Parquet rows by `dlo-data validate`: `mcap_columns.py`; the JSON twin has
no such topic), the release's conforming and HF `Features` (`dlo_data/torch_data/hf.py`).
A column readers hand out as a named array on every record (as `state` and the per-hand
actions are) still needs its field on `EpisodeRecord` and its decode in
`arrow_table.decode_rows`, `sources.Block`, `reader.Episode`.
"""
