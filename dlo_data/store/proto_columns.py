"""Protobuf wire format for many messages at once, as numpy byte columns.

A message is a list of `Seg`s: a (rows, width) uint8 block and, per row, how many of its
leading bytes belong to the message (varints and strings differ in length from row to row,
absent fields and messages have length 0). Nested messages are a tag, the varint of their
length (the sum of their segments' lengths, row by row) and their segments; nothing is
compacted until `assemble`, which lays every row's messages end to end with one boolean
gather. Fields are written in field-number order; scalars equal to their default are written
explicitly where it keeps a layout fixed (a valid encoding: decoders read them as set to the
default), so the bytes decode to the message `SerializeToString` would give, not always to
its exact bytes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

LEN, I64, I32, VARINT = 2, 1, 5, 0


@dataclass
class Seg:
    """(rows or 1, width) bytes and the used length of each row (an int: every row full)."""

    data: np.ndarray
    lens: np.ndarray | int


Msg = list[Seg]


def tag(field: int, wire: int) -> bytes:
    return _varint_bytes((field << 3) | wire)


def _varint_bytes(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def const(b: bytes) -> Seg:
    return Seg(np.frombuffer(b, np.uint8)[None, :], len(b))


def block(a: np.ndarray) -> Seg:
    """Rows of fixed-width bytes ((rows, width) uint8)."""
    return Seg(a, a.shape[1])


def varint(v: np.ndarray) -> Seg:
    """Varints of int64 values (negative ones as their 64-bit two's complement: 10 bytes)."""
    u = np.ascontiguousarray(v, dtype=np.int64).view(np.uint64)
    n = len(u)
    nb = np.ones(n, np.int64)
    x = u >> np.uint64(7)
    while x.any():
        nb += x > 0
        x >>= np.uint64(7)
    k = int(nb.max(initial=1))
    out = np.empty((n, k), np.uint8)
    for i in range(k):
        out[:, i] = ((u >> np.uint64(7 * i)) & np.uint64(0x7F)).astype(np.uint8)
        out[:, i] |= np.where(i < nb - 1, 0x80, 0).astype(np.uint8)
    return Seg(out, nb)


def texts(values: Sequence[bytes]) -> Seg:
    """One length-delimited payload per row: varint length + bytes (field tag not included).

    Each distinct value is serialized once and its rows take it by index: a column of a few
    values over many rows (a release's `perception_status`, "" on every sim row) costs a
    dict lookup a row, not a payload and a row copy in Python (7 us a row before)."""
    codes: dict[bytes, int] = {}
    at = np.fromiter((codes.setdefault(v, len(codes)) for v in values), np.int64, len(values))
    payloads = [_varint_bytes(len(v)) + v for v in codes]
    lens = np.array([len(v) for v in payloads], np.int64)
    body = np.zeros((len(payloads), int(lens.max(initial=0))), np.uint8)
    for i, v in enumerate(payloads):
        body[i, :len(v)] = np.frombuffer(v, np.uint8)
    return Seg(body[at], lens[at])


def decimals(v: np.ndarray) -> Seg:
    """One length-delimited decimal text per row (`str(int)`: "-12", "0", "345")."""
    v = np.asarray(v, np.int64)
    mag = np.abs(v)
    nd = np.ones(len(v), np.int64)
    x = mag // 10
    while x.any():
        nd += x > 0
        x //= 10
    neg = (v < 0).astype(np.int64)
    w = int((nd + neg).max(initial=1))
    text = np.zeros((len(v), w), np.uint8)
    for k in range(w):  # k-th character: '-' or a digit, left-aligned
        place = nd + neg - 1 - k  # the digit's power of ten
        digit = (mag // 10 ** np.clip(place, 0, 18)) % 10
        text[:, k] = np.where(k < neg, ord("-"), ord("0") + digit)
    lens = nd + neg
    head = varint(lens)
    assert head.data.shape[1] == 1  # texts of <= 20 characters
    return Seg(np.concatenate([head.data, text], axis=1), lens + 1)


def rows_of(s: Seg, index: np.ndarray) -> Seg:
    """`s` with its rows picked (e.g. one row per episode repeated over its states)."""
    return Seg(s.data[index], s.lens if isinstance(s.lens, int) else s.lens[index])


def length(msg: Msg, n: int) -> np.ndarray:
    total = np.zeros(n, np.int64)
    for s in msg:
        total += s.lens
    return total


def field(number: int, msg: Msg, n: int) -> Msg:
    """A length-delimited (message) field holding `msg`."""
    size = length(msg, n)
    if (size == size[0]).all() if n else True:
        return [const(tag(number, LEN) + _varint_bytes(int(size[0]) if n else 0)), *msg]
    return [const(tag(number, LEN)), varint(size), *msg]


def only(msg: Msg, present: np.ndarray) -> Msg:
    """`msg` in the rows where `present`, nothing elsewhere."""
    p = present.astype(np.int64)
    return [Seg(s.data, p * s.lens) for s in msg]


def record(n: int, pieces: Sequence[bytes | np.ndarray]) -> np.ndarray:
    """(n, width) bytes of fixed pieces: constant bytes, or (n,) columns written as their
    little-endian bytes (float64 doubles, uint8 bools)."""
    fields = []
    for i, p in enumerate(pieces):
        fields.append((f"f{i}", f"S{len(p)}" if isinstance(p, bytes)
                       else np.dtype(p.dtype).newbyteorder("<")))
    rec = np.empty(n, np.dtype(fields))
    for i, p in enumerate(pieces):
        rec[f"f{i}"] = p
    return rec.view(np.uint8).reshape(n, -1)


def assemble(messages: Sequence[Msg], n: int) -> tuple[memoryview, np.ndarray]:
    """Every row's messages end to end, rows in order: the bytes, and (n, len(messages)) the
    bytes of each message in each row.

    Rows with the same segment lengths (a few kinds per batch: varint widths, which hands
    have markers, absent messages) share one layout: each kind's rows are cut out of the
    padded (n, width) block as a few contiguous column spans, and the rows are joined in
    order (one slice per row)."""
    sizes = np.zeros((n, len(messages)), np.int64)
    datas, lens = [], []
    for j, msg in enumerate(messages):
        for seg in _runs(_merged(msg), n):
            datas.append(seg.data)
            lens.append(np.broadcast_to(np.asarray(seg.lens, np.int64), (n,)))
            sizes[:, j] += lens[-1]
    L = np.stack(lens, axis=1)  # (n, segments)
    row_start = np.concatenate([[0], np.cumsum(L.sum(axis=1))])
    view = np.empty(int(row_start[-1]), np.uint8).data
    varying = np.flatnonzero((L != L[:1]).any(axis=0))
    if len(varying):
        key = np.ascontiguousarray(L[:, varying])
        _, first, kind_of = np.unique(key.view(np.dtype((np.void, key.shape[1] * 8))).ravel(),
                                      return_index=True, return_inverse=True)
        kind_of = kind_of.ravel()
    else:
        first, kind_of = np.zeros(1, np.int64), np.zeros(n, np.int64)
    for k, r0 in enumerate(first.tolist()):
        rows = np.flatnonzero(kind_of == k) if len(first) > 1 else np.arange(n)
        used = [(d, w) for d, w in zip(datas, L[r0].tolist()) if w]
        block = np.empty((len(rows), sum(w for _, w in used)), np.uint8)
        c = 0
        for d, w in used:
            if d.shape[0] == 1:
                block[:, c:c + w] = d[0, :w]
            elif len(rows) == n:
                block[:, c:c + w] = d[:, :w]
            else:
                block[:, c:c + w] = d[rows, :w]
            c += w
        if len(rows) == n:
            return block.reshape(-1).data, sizes
        # runs of consecutive rows of this kind: one copy each
        cut = np.flatnonzero(np.diff(rows) != 1) + 1
        first_p = np.concatenate([[0], cut])
        last_p = np.concatenate([cut, [len(rows)]])
        flat = block.reshape(-1).data
        width = block.shape[1]
        for p0, p1, a, b in zip(first_p.tolist(), last_p.tolist(),
                                row_start[rows[first_p]].tolist(),
                                row_start[rows[last_p - 1] + 1].tolist()):
            view[a:b] = flat[p0 * width:p1 * width]
    return view, sizes


WIDE = 256  # a segment this wide stays on its own in `_runs` (joining would copy it again)


def _runs(msg: Msg, n: int) -> Msg:
    """Adjacent segments that are, row by row, all there or all absent together (a fixed
    block, or a whole message or field present in some rows) as one segment: fewer, wider
    copies in `assemble`. Wide blocks (the point data, `WIDE` bytes or more) are left alone:
    joining one to its neighbours would copy its bytes once more for a copy call saved."""
    out: Msg = []
    group: Msg = []
    key: bytes | None = None

    def flush() -> None:
        if len(group) == 1:
            out.append(group[0])
        elif group:
            w = sum(g.data.shape[1] for g in group)
            data = np.concatenate([np.broadcast_to(g.data, (n, g.data.shape[1]))
                                   for g in group], axis=1)
            first = group[0]
            on = np.asarray(first.lens) == first.data.shape[1]
            out.append(Seg(data, w if isinstance(first.lens, int) else np.where(on, w, 0)))

    for seg in msg:
        w = seg.data.shape[1]
        lens = np.asarray(seg.lens)
        full = lens == w
        binary = bool((full | (lens == 0)).all()) if lens.ndim else True
        k = (np.packbits(np.broadcast_to(full, (n,))).tobytes()
             if binary and w < WIDE else None)
        if k is None or k != key:
            flush()
            group = []
        group.append(seg)
        key = k
        if k is None:
            flush()
            group = []
    flush()
    return out


def _merged(msg: Msg) -> Msg:
    """Adjacent constant segments as one."""
    out: Msg = []
    for s in msg:
        if (out and isinstance(s.lens, int) and isinstance(out[-1].lens, int)
                and s.data.shape[0] == 1 and out[-1].data.shape[0] == 1):
            out[-1] = Seg(np.concatenate([out[-1].data, s.data], axis=1),
                          out[-1].lens + s.lens)
        else:
            out.append(s)
    return out
