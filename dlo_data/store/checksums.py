"""Read-time checksums of a Parquet shard: every byte covered, checked as it is decoded.

A file-wide sha256 in the manifest catches any corruption, but only when someone hashes the
whole file (`validate`, `verify="full"`). Readers decode a row group at a time, so the shard
carries one CRC-32 per row group's byte span (column chunks with their page headers), written in
the footer under `ROW_GROUP_KEY`, and the manifest carries the CRC-32 of the footer itself
(`footer_crc32` on the shard entry). The spans run back to back from byte 0 to the footer and the
footer runs to the end of the file, so a flipped byte anywhere is detected: in a row group when
that group is decoded, in the footer when the shard is opened (`open_dataset` with verify="fast",
or any reader given the manifest's footer CRC).

Why CRC-32 and not sha256: this guards against accidents, not adversaries (the manifest's
sha256, checked by `validate`, does that), and a CRC-32 detects every error burst of up to 32
bits with certainty (so every single-byte flip), and any other damage but for 1 in 2^32, at
twice sha256's speed: reading costs a few percent more (`benchmarks/store.py` prints the ratio).
Parquet's own page CRCs are written too but leave page headers and the footer unchecked.

Shards written before this (e.g. tests/data/old_newton_short) have neither: they open as before and
are checked by `validate` / verify="full" only. A shard whose manifest entry has a footer CRC
but whose footer has no row-group CRCs is treated as corrupt (stripped), never as an old file.
"""

from __future__ import annotations

import json
import mmap
import os
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import pyarrow.parquet as pq

from dlo_data.errors import DatasetCorruptError

ROW_GROUP_KEY = "dlo_data.row_group_crc32"
_TAIL = 8  # footer length (4 bytes, little endian) + "PAR1"


@dataclass(frozen=True)
class Span:
    """Bytes [start, end) of a file and their CRC-32."""

    start: int
    end: int
    crc32: int


class HashingSink:
    """A write-only binary file that hashes what passes through, cut into spans at `mark()`.

    Handed to `pq.ParquetWriter`, it yields each row group's span in the same pass that writes
    it (no re-read), and after `close()` of the writer the remaining bytes are the footer.
    """

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self._pos = 0
        self._start = 0
        self._crc = 0
        self.spans: list[Span] = []

    # the file protocol pyarrow needs
    closed = False

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        view = memoryview(data).cast("B")
        self._f.write(view)
        self._crc = zlib.crc32(view, self._crc)
        self._pos += len(view)
        return len(view)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:  # the caller closes the real file
        self.flush()

    def mark(self) -> Span:
        """End the current span here and start the next."""
        span = Span(self._start, self._pos, self._crc)
        self._start, self._crc = self._pos, 0
        self.spans.append(span)
        return span

    def tail(self) -> Span:
        """The bytes since the last mark (after the writer closed: the footer)."""
        return Span(self._start, self._pos, self._crc)


def encode_spans(spans: Sequence[Span]) -> str:
    return json.dumps([[s.start, s.end, s.crc32] for s in spans], separators=(",", ":"))


def _corrupt(msg: str, path: Path | str) -> DatasetCorruptError:
    return DatasetCorruptError(msg, file=str(path))


def footer_span(data: Any, path: Path | str) -> tuple[int, int]:
    """[start, end) of the footer (thrift metadata + length + magic) of a whole-file buffer."""
    size = len(data)
    if size < 12 or bytes(data[size - 4:]) != b"PAR1":
        raise _corrupt("not a Parquet file (no PAR1 magic at the end)", path)
    n = int.from_bytes(bytes(data[size - _TAIL: size - 4]), "little")
    start = size - _TAIL - n
    if start < 4:
        raise _corrupt(f"footer length {n} B does not fit the file's {size} B", path)
    return start, size


def recorded_spans(pf: pq.ParquetFile, path: Path | str) -> list[Span] | None:
    """The row-group spans the footer records, checked against the footer's own offsets.

    None for a shard written without read checksums. The spans must tile the file from byte 0
    to the footer and each row group's column chunks must lie inside its span, so a footer that
    points a reader elsewhere fails here rather than decoding unhashed bytes.
    """
    raw = (pf.metadata.metadata or {}).get(ROW_GROUP_KEY.encode())
    if raw is None:
        return None
    try:
        spans = [Span(int(a), int(b), int(c)) for a, b, c in json.loads(raw)]
    except (ValueError, TypeError) as exc:
        raise _corrupt(f"row-group checksums in the footer are unreadable ({exc})", path) from exc
    md = pf.metadata
    if len(spans) != md.num_row_groups:
        raise _corrupt(f"footer lists {len(spans)} row-group checksums for "
                       f"{md.num_row_groups} row groups", path)
    at = 0
    for g, s in enumerate(spans):
        rg = md.row_group(g)
        lo, hi = chunk_bounds(rg)
        if s.start != at or not s.start <= lo <= hi <= s.end:
            raise _corrupt(f"row group {g}'s byte range disagrees with its checksum entry", path)
        at = s.end
    return spans


def chunk_bounds(rg: Any) -> tuple[int, int]:
    """First and one-past-last byte of a row group's column chunks (from the footer)."""
    starts, ends = [], []
    for j in range(rg.num_columns):
        c = rg.column(j)
        s = (c.dictionary_page_offset if c.has_dictionary_page and c.dictionary_page_offset
             else c.data_page_offset)
        starts.append(s)
        ends.append(s + c.total_compressed_size)
    return min(starts), max(ends)


def check_span(data: Any, span: Span, what: str, path: Path | str) -> None:
    """Raise unless `data` (the bytes of `span`) has the recorded CRC-32."""
    if len(data) != span.end - span.start or zlib.crc32(data) != span.crc32:
        raise _corrupt(f"{what} fails its CRC-32 check (bytes {span.start}..{span.end} "
                       "corrupted)", path)


class ShardBytes:
    """A shard memory-mapped for hashing its spans (the same pages pyarrow then decodes)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        fd = os.open(path, os.O_RDONLY)
        try:
            size = os.fstat(fd).st_size
            self._map = mmap.mmap(fd, size, access=mmap.ACCESS_READ) if size else None
        finally:
            os.close(fd)
        self.view = memoryview(self._map) if self._map is not None else memoryview(b"")

    def check(self, span: Span, what: str) -> None:
        with self.view[span.start: span.end] as part:  # released at once: the map can close
            check_span(part, span, what, self.path)

    def check_footer(self, crc32: int) -> None:
        start, end = footer_span(self.view, self.path)
        self.check(Span(start, end, crc32), "footer")

    def check_group(self, g: int, span: Span) -> None:
        self.check(span, f"row group {g}")

    def close(self) -> None:
        self.view.release()
        if self._map is not None:
            self._map.close()


def check_footer_of(path: Path, crc32: int) -> None:
    """Raise unless the shard's footer bytes have the CRC-32 the manifest records."""
    b = ShardBytes(path)
    try:
        b.check_footer(crc32)
    finally:
        b.close()

