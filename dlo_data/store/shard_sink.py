"""The one place shard files are written: a Parquet shard, its MCAP twin, its manifest entry.

`DatasetWriter.commit` and `dlo-data release` both hand their episodes here, so the row-group
cut, the footer checksums, the temporary-name-then-rename commit and the `ShardEntry` (sizes,
sha256, footer CRC-32) are the same for every shard whoever produced it. Both files are finished
under temporary names before either gets its final one; a crash leaves only `.tmp` files, which
the next writer removes. The two are written at the same time (Parquet in a thread, the MCAP
encoder in threads of its own): what is committed, and when, is unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import pyarrow as pa

from dlo_data.records import EpisodeRecord
from dlo_data.store.atomic import commit_file, remove_quietly, sha256_file, tmp_path_for
from dlo_data.store.manifest import FileEntry, ShardEntry
from dlo_data.store.mcap_shard import DEFAULT_ENCODING, write_mcap_shard
from dlo_data.store.parquet_shard import write_parquet_shard

BYTES_PER_ROW = 900  # estimate of one stored row: ~0.8 KB of state plus action and diagnostics
DEFAULT_SHARD_BYTES = 128 << 20
DEFAULT_ROW_GROUP_BYTES = 8 << 20


def row_group_bounds(rows_per_episode: Sequence[int],
                     row_group_bytes: int = DEFAULT_ROW_GROUP_BYTES) -> list[int]:
    """Row offsets where row groups start: whole episodes, a new group once ~row_group_bytes."""
    bounds: list[int] = []
    rows_so_far, group_rows = 0, 0
    for n in rows_per_episode:
        if not bounds or group_rows * BYTES_PER_ROW >= row_group_bytes:
            bounds.append(rows_so_far)
            group_rows = 0
        rows_so_far += n
        group_rows += n
    return bounds


def _write_both(table: pa.Table, records: Sequence[EpisodeRecord], pq_tmp: Path,
                mc_tmp: Path | None, bounds: list[int], metadata: Mapping[str, str],
                checksums: bool, mcap_starts: Mapping[int, float] | None,
                mcap_encoding: str = DEFAULT_ENCODING) -> tuple[int | None, str | None]:
    """Both temporaries written; returns the footer's CRC-32 and the MCAP file's sha256, taken
    as it was written (no read-back). pyarrow's write runs outside the GIL beside the MCAP
    encoder."""
    if mc_tmp is None:
        return write_parquet_shard(table, pq_tmp, bounds, dict(metadata),
                                   checksums=checksums), None
    from concurrent.futures import ThreadPoolExecutor

    mc_tmp.parent.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="parquet-shard") as pool:
        parquet = pool.submit(write_parquet_shard, table, pq_tmp, bounds, dict(metadata),
                              checksums=checksums)
        try:
            mcap_sha256 = write_mcap_shard(records, mc_tmp, mcap_starts, encoding=mcap_encoding,
                                           sha256=True, table=table)  # /rope/columns from it
        finally:
            footer = parquet.result()  # its error first: the shard is the Parquet
    return footer, mcap_sha256


def write_shard(
    root: Path,
    shard_id: int,
    table: pa.Table,
    records: Sequence[EpisodeRecord],
    *,
    parquet_path: str,
    mcap_path: str | None,
    metadata: Mapping[str, str],
    row_group_bytes: int = DEFAULT_ROW_GROUP_BYTES,
    checksums: bool = True,
    mcap_starts: Mapping[int, float] | None = None,
    mcap_encoding: str = DEFAULT_ENCODING,
) -> ShardEntry:
    """Write and commit one shard under `root`; returns its manifest entry (not yet saved).

    `table` holds the stored rows of `records` in the same order (one row per state); the
    records feed the MCAP twin (skipped when `mcap_path` is None) at `mcap_starts` on its log
    clock, in `mcap_encoding` ("protobuf" or "json"). Paths are relative to `root`, folders are
    created as needed.
    """
    bounds = row_group_bounds([r.states.shape[0] for r in records], row_group_bytes)
    pq_final = root / parquet_path
    pq_final.parent.mkdir(parents=True, exist_ok=True)
    pq_tmp = tmp_path_for(pq_final)
    mc_final = root / mcap_path if mcap_path is not None else None
    mc_tmp = tmp_path_for(mc_final) if mc_final is not None else None
    try:
        footer_crc32, mcap_sha256 = _write_both(table, records, pq_tmp, mc_tmp, bounds,
                                                metadata, checksums, mcap_starts, mcap_encoding)
        commit_file(pq_tmp, pq_final)
        mcap_entry = None
        if mc_final is not None and mc_tmp is not None and mcap_path is not None:
            commit_file(mc_tmp, mc_final)
            mcap_entry = FileEntry(mcap_path, mc_final.stat().st_size,
                                   mcap_sha256 or sha256_file(mc_final))
        return ShardEntry(
            id=shard_id,
            rows=table.num_rows,
            episodes=len(records),
            transitions=sum(r.n_transitions for r in records),
            parquet=FileEntry(parquet_path, pq_final.stat().st_size, sha256_file(pq_final)),
            mcap=mcap_entry,
            footer_crc32=footer_crc32,
        )
    except BaseException:  # a full disk, an I/O error, an interrupt: nothing of this shard
        # stays, neither temporaries nor a file already renamed in (no manifest names it yet)
        for p in (pq_tmp, mc_tmp, pq_final, mc_final):
            if p is not None:
                remove_quietly(p)
        raise
