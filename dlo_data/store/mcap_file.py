"""MCAP files chunk by chunk: the record layout of the MCAP spec, with messages handed in bulk.

Why not `mcap.writer.Writer`: it builds every message record in Python (struct packs, index
tuples), millions per dataset, which was most of the writer's time. Here a chunk's message
records arrive as one byte string built with numpy (`message_records`), and the chunk, its
message indexes and the summary are written once per chunk. The small records (header,
schemas, channels, chunk index, statistics, metadata, footer) are serialised by the `mcap`
library's own record classes, and the file is laid out as its Writer lays it out (but for
the schemas and channels, written before the first chunk instead of inside it, as the spec
allows): a message index per channel after each chunk, the schemas and channels repeated in
the summary, chunk and metadata indexes, statistics and summary offsets, the footer's summary
CRC, the data section CRC. Chunks are built (compressed, framed) apart from the file
(`build_chunk`), so several can be built at once and written in order.
`tests/test_mcap_file.py` reads the result with `mcap.reader` (validate_crcs=True) and the
non-seeking stream reader, which checks the data section CRC.

`iter_chunk_messages` is the other direction for our own checks: chunks in file order, CRC
checked, message records scanned without building a Python object per message.
"""

from __future__ import annotations

import struct
import threading
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
_MSG_HEADER = np.dtype([("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"),
                        ("log", "<u8"), ("pub", "<u8")])  # packed: 31 bytes
MSG_HEADER_BYTES = _MSG_HEADER.itemsize
_OP_MESSAGE = 0x05
_OP_MESSAGE_INDEX = 0x07


def message_headers(channel: int, lengths: np.ndarray, sequence: np.ndarray,
                    log_time: np.ndarray) -> np.ndarray:
    """(n, 31) uint8: opcode, record length, channel, sequence, log and publish time of n
    message records whose data are `lengths` bytes long."""
    h = np.zeros(len(lengths), _MSG_HEADER)
    h["op"] = _OP_MESSAGE
    h["len"] = np.asarray(lengths, np.uint64) + (MSG_HEADER_BYTES - 9)
    h["channel"] = channel
    h["seq"] = sequence
    h["log"] = log_time
    h["pub"] = log_time
    return h.view(np.uint8).reshape(len(lengths), MSG_HEADER_BYTES)


@dataclass
class ChunkMessages:
    """One chunk's message records (concatenated, file order) and, per channel, the log time
    and the offset (from the start of `records`) of each of its messages."""

    records: bytes | memoryview
    index: Mapping[int, tuple[np.ndarray, np.ndarray]]  # channel -> (log times, offsets)
    start_time: int
    end_time: int


@dataclass
class BuiltChunk:
    """A chunk record and its message index records, ready to be written anywhere: what
    `build_chunk` makes (compression and CRC included) so that chunks can be built in
    parallel and written in order."""

    record: bytes
    indexes: list[tuple[int, bytes]]  # (channel, message index record)
    counts: dict[int, int]
    start_time: int
    end_time: int
    compressed_size: int
    uncompressed_size: int


# zstd's "fast" strategy as level 1 has it, with a 4 KB hash table (hash_log 12 instead of
# level 1's larger one) and 4-byte matches: on the twin's ~1 MiB chunks 3 % smaller and ~7 %
# faster than level 1 (docs/interop.md); any zstd decoder reads it
FAST_ZSTD = dict(window_log=19, hash_log=12, chain_log=12, search_log=1, min_match=4,
                 target_length=0, strategy=1)
_COMPRESSORS = threading.local()


def _compressor(level: int | None) -> Any:
    """This thread's zstd compressor for `level` (None: `FAST_ZSTD`), made once."""
    import zstandard

    cache: dict[Any, Any] = _COMPRESSORS.__dict__
    if level not in cache:
        cache[level] = (zstandard.ZstdCompressor(level=level) if level is not None else
                        zstandard.ZstdCompressor(
                            compression_params=zstandard.ZstdCompressionParameters(**FAST_ZSTD)))
    return cache[level]


def build_chunk(chunk: ChunkMessages, *, compression_level: int | None = None) -> BuiltChunk:
    """Compress and frame one chunk (zstd: `FAST_ZSTD`, or that level) with its per-channel
    message indexes."""
    from mcap.records import Chunk

    data = chunk.records
    compressed = _compressor(compression_level).compress(data)
    record = _record(Chunk(
        compression="zstd", data=compressed, message_start_time=chunk.start_time,
        message_end_time=chunk.end_time, uncompressed_crc=zlib.crc32(data),
        uncompressed_size=len(data)))
    indexes = []
    counts = {}
    for channel, (times, offs) in chunk.index.items():
        if len(times) == 0:
            continue
        pairs = np.empty((len(times), 2), "<u8")
        pairs[:, 0] = times
        pairs[:, 1] = offs
        body = struct.pack("<HI", channel, pairs.nbytes) + pairs.tobytes()
        indexes.append((channel, struct.pack("<BQ", _OP_MESSAGE_INDEX, len(body)) + body))
        counts[channel] = len(times)
    return BuiltChunk(record, indexes, counts, chunk.start_time, chunk.end_time,
                      len(compressed), len(data))


def _record(rec: object) -> bytes:
    """One record serialised by the mcap library's own record class."""
    from mcap.data_stream import RecordBuilder

    b = RecordBuilder()
    rec.write(b)  # type: ignore[attr-defined]
    return b.end()


class ChunkedWriter:
    """Writes one MCAP file: `start`, `register` the channels, chunks (`write_chunk` of
    `build_chunk`s, in order), metadata, `finish`. With `sha256`, `digest()` after `finish` is
    the file's sha256, taken while writing (no read-back)."""

    def __init__(self, stream: IO[bytes], *, sha256: bool = False) -> None:
        import hashlib

        self._f = stream
        self._hash = hashlib.sha256() if sha256 else None  # of every byte, as written
        self._pos = 0
        self._data_crc = 0
        self._schemas: list = []
        self._channels: list = []
        self._chunk_indexes: list = []
        self._metadata_indexes: list = []
        self._counts: dict[int, int] = {}
        self._start: int | None = None
        self._end = 0

    def _write(self, data: bytes, *, data_section: bool = True) -> None:
        self._f.write(data)
        if self._hash is not None:
            self._hash.update(data)
        self._pos += len(data)
        if data_section:
            self._data_crc = zlib.crc32(data, self._data_crc)

    def start(self, *, profile: str, library: str) -> None:
        from mcap.records import Header

        self._write(MAGIC)
        self._write(_record(Header(profile=profile, library=library)))

    def register(self, topic: str, schema_name: str, schema_data: bytes, *,
                 schema_encoding: str, message_encoding: str) -> int:
        """A schema and a channel of its own, written before any chunk (and repeated in the
        summary); returns the channel id (1, 2, ...)."""
        from mcap.records import Channel, Schema

        schema = Schema(id=len(self._schemas) + 1, data=schema_data, encoding=schema_encoding,
                        name=schema_name)
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema.id, metadata={})
        self._schemas.append(schema)
        self._channels.append(channel)
        self._write(_record(schema) + _record(channel))
        return channel.id

    def write_chunk(self, built: BuiltChunk) -> None:
        from mcap.records import ChunkIndex

        chunk_start = self._pos
        self._write(built.record)
        offsets: dict[int, int] = {}
        at = self._pos
        for channel, rec in built.indexes:
            offsets[channel] = at
            at += len(rec)
        blob = b"".join(rec for _, rec in built.indexes)
        self._write(blob)
        for channel, n in built.counts.items():
            self._counts[channel] = self._counts.get(channel, 0) + n
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=built.start_time, message_end_time=built.end_time,
            chunk_start_offset=chunk_start, chunk_length=len(built.record),
            message_index_offsets=offsets, message_index_length=len(blob),
            compression="zstd", compressed_size=built.compressed_size,
            uncompressed_size=built.uncompressed_size))
        self._start = built.start_time if self._start is None else min(self._start,
                                                                       built.start_time)
        self._end = max(self._end, built.end_time)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex

        rec = _record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(rec),
                                                    name=name))
        self._write(rec)

    def finish(self) -> None:
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self._write(_record(DataEnd(data_section_crc=self._data_crc)))
        summary_start = self._pos
        groups: list[tuple[int, bytes]] = [
            (0x03, b"".join(_record(s) for s in self._schemas)),
            (0x04, b"".join(_record(c) for c in self._channels)),
            (0x0B, _record(Statistics(
                attachment_count=0, channel_count=len(self._channels),
                channel_message_counts=dict(sorted(self._counts.items())),
                chunk_count=len(self._chunk_indexes),
                message_count=sum(self._counts.values()),
                message_start_time=self._start or 0, message_end_time=self._end,
                metadata_count=len(self._metadata_indexes), schema_count=len(self._schemas)))),
            (0x08, b"".join(_record(c) for c in self._chunk_indexes)),
            (0x0D, b"".join(_record(m) for m in self._metadata_indexes)),
        ]
        summary = b""
        offsets = b""
        for opcode, blob in groups:
            if blob:
                offsets += _record(SummaryOffset(
                    group_opcode=opcode, group_start=summary_start + len(summary),
                    group_length=len(blob)))
                summary += blob
        summary_offset_start = summary_start + len(summary)
        summary += offsets
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", 0x02, 8 + 8 + 4, summary_start,
                                     summary_offset_start), crc)
        self._write(summary, data_section=False)
        self._write(_record(Footer(summary_start=summary_start,
                                   summary_offset_start=summary_offset_start,
                                   summary_crc=crc)), data_section=False)
        self._write(MAGIC, data_section=False)

    def digest(self) -> str:
        """sha256 (hex) of everything written so far (`sha256=True` only)."""
        if self._hash is None:
            raise ValueError("ChunkedWriter made without sha256=True")
        return self._hash.hexdigest()


# -- reading: chunks in file order -----------------------------------------------------------
def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import importlib

        return bytes(importlib.import_module("lz4.frame").decompress(data))
    if compression == "":
        return data
    raise ValueError(f"unknown chunk compression {compression!r}")


def iter_chunks(stream: IO[bytes]) -> Iterator[tuple[bytes, Mapping[int, object]]]:
    """(records, channels by id) of every chunk in file order, decompressed and CRC checked.
    Needs a chunk index (every file the store writes has one); ValueError when there is none."""
    from mcap.reader import make_reader

    summary = make_reader(stream, validate_crcs=True).get_summary()
    if summary is None or not summary.chunk_indexes:
        raise ValueError("no chunk index")
    for _ci, data in iter_indexed_chunks(stream, summary):
        yield data, summary.channels


def iter_indexed_chunks(stream: IO[bytes], summary: object) -> Iterator[tuple[object, bytes]]:
    """(chunk index, records) of every chunk of `summary` in file order, decompressed and CRC
    checked."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    for ci in sorted(summary.chunk_indexes,  # type: ignore[attr-defined]
                     key=lambda c: c.chunk_start_offset):
        stream.seek(ci.chunk_start_offset + 1 + 8)
        chunk = Chunk.read(ReadDataStream(stream))
        data = _decompress(chunk.compression, chunk.data, chunk.uncompressed_size)
        if len(data) != chunk.uncompressed_size:
            raise ValueError(f"chunk at {ci.chunk_start_offset}: {len(data)} bytes, "
                             f"expected {chunk.uncompressed_size}")
        if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
            raise ValueError(f"chunk at {ci.chunk_start_offset}: CRC mismatch")
        yield ci, data


def indexed_messages(stream: IO[bytes], chunk_index: object, data: bytes, channel: int
                     ) -> tuple[np.ndarray, list[bytes]] | None:
    """(log times, data) of `channel`'s messages in one chunk (`data`: its records), found
    through the chunk's message index record instead of a scan of every record; None when the
    chunk has no message index for the channel. ValueError when the index points at anything
    but that channel's message records."""
    at = chunk_index.message_index_offsets.get(channel)  # type: ignore[attr-defined]
    if at is None:
        return None
    stream.seek(at)
    head = stream.read(15)
    op, _length, ch, size = struct.unpack("<BQHI", head)
    if op != _OP_MESSAGE_INDEX or ch != channel or size % 16:
        raise ValueError(f"no message index of channel {channel} at {at}")
    pairs = np.frombuffer(stream.read(size), "<u8").reshape(-1, 2)
    if len(pairs) * 16 != size:
        raise ValueError(f"message index at {at} cut short")
    offs = pairs[:, 1].astype(np.int64)
    buf = np.frombuffer(data, np.uint8)
    if len(offs) and (offs.min() < 0 or offs.max() + MSG_HEADER_BYTES > len(buf)):
        raise ValueError("message index points outside its chunk")
    heads = buf[offs[:, None] + np.arange(MSG_HEADER_BYTES)].copy().view(_MSG_HEADER).ravel()
    ends = offs + 9 + heads["len"].astype(np.int64)
    if ((heads["op"] != _OP_MESSAGE).any() or (heads["channel"] != channel).any()
            or (heads["len"] < MSG_HEADER_BYTES - 9).any() or (ends > len(buf)).any()
            or (heads["log"] != pairs[:, 0]).any()):
        raise ValueError(f"message index of channel {channel} does not match its chunk")
    starts = (offs + MSG_HEADER_BYTES).tolist()
    return heads["log"], [data[a:b] for a, b in zip(starts, ends.tolist())]


def chunk_messages(data: bytes, channels: set[int] | None = None
                   ) -> Iterator[tuple[int, int, bytes]]:
    """(channel id, log time, data) of the messages in one chunk's records, in order; only
    `channels` when given. Other records (schemas, channels) are skipped."""
    unpack = struct.Struct("<BQH4xQ").unpack_from  # opcode, length, channel, (seq), log time
    length_of = struct.Struct("<Q").unpack_from
    at, end = 0, len(data)
    while at < end:
        if data[at] == _OP_MESSAGE:
            _op, length, channel, log_time = unpack(data, at)
            if length < MSG_HEADER_BYTES - 9:
                raise ValueError("message record shorter than its header")
        else:
            (length,), channel = length_of(data, at + 1), -1
        stop = at + 9 + length
        if stop > end:
            raise ValueError("record runs past the end of its chunk")
        if channel >= 0 and (channels is None or channel in channels):
            yield channel, log_time, data[at + MSG_HEADER_BYTES:stop]
        at = stop


def iter_chunk_messages(stream: IO[bytes], channels: set[int] | None = None
                        ) -> Iterator[tuple[int, int, bytes]]:
    """(channel id, log time, data) of every message, chunk by chunk in file order (no
    log-time merge), each chunk's CRC checked; only `channels` when given."""
    for data, _ in iter_chunks(stream):
        yield from chunk_messages(data, channels)
