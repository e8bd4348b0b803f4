"""Named paths of the on-disk layout, so no module spells a file name twice."""

from __future__ import annotations

MANIFEST = "manifest.json"
PARQUET_DIR = "data"
MCAP_DIR = "mcap"
TMP_PREFIX = ".tmp-"
WRITER_LOCK = ".writer.lock"  # flock of the one writer (store/lock.py)
FORMAT_NAME = "dlo-data"


def parquet_shard_path(shard_id: int) -> str:
    return f"{PARQUET_DIR}/shard-{shard_id:05d}.parquet"


def mcap_shard_path(shard_id: int) -> str:
    return f"{MCAP_DIR}/shard-{shard_id:05d}.mcap"
