"""Read single Parquet row groups (= whole episodes) of a remote shard by byte range.

For looking at a few episodes of a large remote dataset without downloading whole shards: the
footer and the byte span of one row group are fetched (two ranged reads), nothing else. A file's
sha256 cannot vouch for part of it, so these reads are checked structurally instead (footer
readable, schema version, row count equal to the manifest's, the episode's id and steps at the
rows the manifest's index names). Training reads whole, sha256-verified shards.
"""

from __future__ import annotations

import io
from bisect import bisect_right
from typing import Any

import pyarrow.parquet as pq

from dlo_data.errors import DatasetCorruptError
from dlo_data.remote.fetch import RetryPolicy, fetch_range
from dlo_data.schema import check_readable

FOOTER_GUESS = 64 << 10


class RangeFile(io.RawIOBase):
    """A read-only file over a remote object that keeps the byte ranges it has fetched."""

    def __init__(self, fs: Any, path: str, size: int, *, url: str, policy: RetryPolicy) -> None:
        super().__init__()
        self.fs, self.path, self.size, self.url, self.policy = fs, path, size, url, policy
        self.pos = 0
        self._spans: list[tuple[int, bytes]] = []  # (start, data), never overlapping
        self.requests = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self.pos, io.SEEK_END: self.size}[whence]
        self.pos = max(0, base + offset)
        return self.pos

    def prefetch(self, start: int, end: int) -> None:
        """Make bytes [start, end) local, fetching only the gaps between ranges already held."""
        self._read(max(0, start), min(self.size, end))

    def _read(self, start: int, end: int) -> bytes:
        out, pos = [], start
        while pos < end:
            held = next(((s, d) for s, d in self._spans if s <= pos < s + len(d)), None)
            if held is not None:
                s, d = held
                piece = d[pos - s: min(end, s + len(d)) - s]
            else:
                nxt = min([s for s, _ in self._spans if s > pos] + [end])
                self.requests += 1
                piece = fetch_range(self.fs, self.path, pos, nxt, url=self.url,
                                    policy=self.policy)
                self._spans.append((pos, piece))
            out.append(piece)
            pos += len(piece)
        return b"".join(out)

    def forget(self, start: int, end: int) -> None:
        """Drop held bytes overlapping [start, end): a decoded row group needs them no more."""
        self._spans = [(s, d) for s, d in self._spans if s + len(d) <= start or s >= end]

    def readinto(self, b: Any) -> int:
        end = min(self.size, self.pos + len(b))
        if end <= self.pos:
            return 0
        data = self._read(self.pos, end)
        n = len(data)
        b[:n] = data
        self.pos += n
        return n


class RowGroupReader:
    """Row groups of one remote shard, fetched one at a time by byte range."""

    def __init__(self, fs: Any, path: str, size: int, rows: int, *, url: str,
                 policy: RetryPolicy) -> None:
        self.url = url
        self.file = RangeFile(fs, path, size, url=url, policy=policy)
        self.file.prefetch(size - FOOTER_GUESS, size)
        try:
            self.pf = pq.ParquetFile(self.file)
        except Exception as exc:
            raise DatasetCorruptError(f"unreadable Parquet footer ({exc})", file=url) from exc
        meta = self.pf.schema_arrow.metadata or {}
        check_readable(meta.get(b"dlo_data.schema_version", b"?").decode(), file=url)
        md = self.pf.metadata
        if md.num_rows != rows:
            raise DatasetCorruptError(f"{md.num_rows} rows in the footer, the manifest says "
                                      f"{rows}", file=url)
        self.first_rows = [0]
        for i in range(md.num_row_groups):
            self.first_rows.append(self.first_rows[-1] + md.row_group(i).num_rows)

    def group_of(self, row: int) -> int:
        return bisect_right(self.first_rows, row) - 1

    def read(self, i: int) -> Any:
        """Row group i as an Arrow table (one ranged read for all its column chunks)."""
        rg = self.pf.metadata.row_group(i)
        starts, ends = [], []
        for j in range(rg.num_columns):
            c = rg.column(j)
            s = c.dictionary_page_offset if c.has_dictionary_page and c.dictionary_page_offset \
                else c.data_page_offset
            starts.append(s)
            ends.append(s + c.total_compressed_size)
        self.file.prefetch(min(starts), max(ends))
        try:
            return self.pf.read_row_group(i)
        finally:  # the caller keeps the decoded table; holding its bytes too would only grow
            self.file.forget(min(starts), max(ends))
