"""Read single Parquet row groups (= whole episodes) of a remote shard by byte range.

For looking at a few episodes of a large remote dataset without downloading whole shards: the
footer and the byte span of one row group are fetched (two ranged reads), nothing else. A file's
sha256 cannot vouch for part of it, so shards written with read checksums are checked by the
row group's own CRC-32 (recorded in the footer) and the footer's (recorded in the manifest, when
the caller passes it); older shards are checked structurally (footer readable, column types and
schema version as `store.shard_reader` checks every open, row count equal to the manifest's,
the episode's id and steps at the rows the manifest's index names). Training reads whole,
sha256-verified shards.
"""

from __future__ import annotations

import io
from bisect import bisect_right
from typing import Any

import pyarrow.parquet as pq

from dlo_data.errors import DatasetCorruptError
from dlo_data.remote.fetch import RetryPolicy, fetch_range
from dlo_data.store.checksums import Span, check_span, chunk_bounds, recorded_spans
from dlo_data.store.shard_reader import check_footer_schema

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
                 policy: RetryPolicy, footer_crc32: int | None = None) -> None:
        self.url = url
        self.file = RangeFile(fs, path, size, url=url, policy=policy)
        self.file.prefetch(size - FOOTER_GUESS, size)
        if footer_crc32 is not None:
            self._check_footer(size, footer_crc32)
        try:
            self.pf = pq.ParquetFile(self.file)
        except Exception as exc:
            raise DatasetCorruptError(f"unreadable Parquet footer ({exc})", file=url) from exc
        check_footer_schema(self.pf.schema_arrow, file=url)  # types and version, as any open
        md = self.pf.metadata
        if md.num_rows != rows:
            raise DatasetCorruptError(f"{md.num_rows} rows in the footer, the manifest says "
                                      f"{rows}", file=url)
        self.spans = recorded_spans(self.pf, url)
        if self.spans is None and footer_crc32 is not None:
            raise DatasetCorruptError("the manifest says this shard carries row-group "
                                      "checksums but its footer has none", file=url)
        self.first_rows = [0]
        for i in range(md.num_row_groups):
            self.first_rows.append(self.first_rows[-1] + md.row_group(i).num_rows)

    def _check_footer(self, size: int, crc32: int) -> None:
        tail = self.file._read(max(0, size - 8), size)
        n = int.from_bytes(tail[:4], "little") if len(tail) == 8 else size
        start = size - 8 - n
        if start < 4:
            raise DatasetCorruptError(f"footer length {n} B does not fit the file", file=self.url)
        check_span(self.file._read(start, size), Span(start, size, crc32), "footer", self.url)

    def group_of(self, row: int) -> int:
        return bisect_right(self.first_rows, row) - 1

    def read(self, i: int) -> Any:
        """Row group i as an Arrow table (one ranged read for all its column chunks)."""
        lo, hi = chunk_bounds(self.pf.metadata.row_group(i))
        span = self.spans[i] if self.spans is not None else None
        if span is not None:  # the span covers the chunks (checked by recorded_spans)
            lo, hi = span.start, span.end
        self.file.prefetch(lo, hi)
        try:
            if span is not None:  # a partial read can be vouched for by its own CRC-32
                check_span(self.file._read(lo, hi), span, f"row group {i}", self.url)
            return self.pf.read_row_group(i)
        finally:  # the caller keeps the decoded table; holding its bytes too would only grow
            self.file.forget(lo, hi)
