"""JSON text for many messages at once, built as byte columns with numpy.

Why: the MCAP twin holds ~4.5 JSON messages per state (millions per dataset), and
`json.dumps` per message was most of the writer's time. Every message of one topic has the
same shape, so its text is a row of fixed-width fields: constant pieces (keys, braces) and
values written as digits into (rows, width) uint8 columns. Unused width is NUL, which JSON
text never contains (json.dumps escapes U+0000); NUL only ever stands before or after a
token (the sign sits right before the first digit), so turning every NUL into a space gives
valid JSON that parses as the compact text would, with every message of a batch the same
width. A piece of a message (a grasp marker) is left out by zeroing its bytes.

Numbers: integers exactly; floats either in fixed point (`fixed`, k = rint(v x 10^d) written
exactly, so the parsed value is `np.round(v, d)`), or as Python's shortest repr (`reprs`,
exact round trip, for the few values per state that must stay exact).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

Column = np.ndarray  # (rows, width) uint8, NUL = nothing
_ZERO = ord("0")


def const(text: str | bytes, rows: int) -> Column:
    """The same bytes in every row (a read-only broadcast view, copied on concatenation)."""
    b = text.encode() if isinstance(text, str) else text
    return np.broadcast_to(np.frombuffer(b, np.uint8), (rows, len(b)))


def _digits(a: np.ndarray, width: int) -> np.ndarray:
    """(..., width) ASCII digits of non-negative int64 `a`, most significant first."""
    out = np.empty((*a.shape, width), np.uint8)
    rest = a.copy()
    for i in range(width - 1, -1, -1):
        rest, d = np.divmod(rest, 10)
        out[..., i] = d
    out += _ZERO
    return out


def _n_digits(a: np.ndarray) -> int:
    m = int(a.max()) if a.size else 0
    return max(1, len(str(m)))


def integers(values: np.ndarray) -> Column:
    """Integers (any int dtype that fits int64) as JSON numbers, no leading zeros."""
    v = np.asarray(values, np.int64)
    flat = v.reshape(-1)
    neg = flat < 0
    a = np.abs(flat)
    w = _n_digits(a)
    dig = _digits(a, w)
    if w > 1:  # leading zeros (never the units digit) -> NUL
        lead = np.cumprod(dig[:, :-1] == _ZERO, axis=1).astype(bool)
        dig[:, :-1][lead] = 0
    return _signed(dig, neg).reshape(*v.shape, w + 1)


def _signed(dig: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """(m, w) digits with leading NULs -> (m, w + 1): '-' right before the first digit of
    the negative ones (NUL may become whitespace: '- 5' would not be JSON)."""
    m, w = dig.shape
    out = np.zeros((m, w + 1), np.uint8)
    out[:, 1:] = dig
    lead = np.count_nonzero(dig == 0, axis=1)  # the NULs are all leading
    out[np.arange(m), lead] = np.where(neg, ord("-"), 0)
    return out


def fixed(values: np.ndarray, decimals: int) -> Column:
    """Floats rounded to `decimals` places, as JSON numbers with no trailing zeros (at least
    one decimal kept): json.loads gives back exactly `np.round(values, decimals)`."""
    v = np.asarray(values, np.float64)
    k = np.rint(v.reshape(-1) * 10.0 ** decimals).astype(np.int64)
    neg = k < 0
    ip, fp = np.divmod(np.abs(k), 10 ** decimals)
    w = _n_digits(ip)
    if w <= _INT_TABLE_DIGITS:  # table lookups: one gather per part instead of a pass per digit
        idig = _int_table()[ip][:, _INT_TABLE_DIGITS - w:]
    else:
        idig = _digits(ip, w)
        lead = np.cumprod(idig[:, :-1] == _ZERO, axis=1).astype(bool)
        idig[:, :-1][lead] = 0
    if decimals <= _FRAC_TABLE_DIGITS:
        fdig = _frac_table(decimals)[fp]
    else:
        fdig = _digits(fp, decimals)
        trail = np.cumprod(fdig[:, :0:-1] == _ZERO, axis=1)[:, ::-1].astype(bool)
        fdig[:, 1:][trail] = 0
    out = np.empty((k.size, 2 + w + decimals), np.uint8)
    out[:, :1 + w] = _signed(np.ascontiguousarray(idig), neg)
    out[:, 1 + w] = ord(".")
    out[:, 2 + w:] = fdig
    return out.reshape(*v.shape, out.shape[1])


def fixed8(values: np.ndarray, decimals: int) -> np.ndarray | None:
    """`fixed` packed into one uint64 per value (its 8 bytes, little-endian, are the text:
    sign or NUL, one integer digit, '.', 5 decimals), or None when the values need another
    layout (decimals other than 5, |value| >= 10). Why: a value is then one machine word, so
    a message of many numbers is filled with a few whole-array operations instead of per-row
    byte copies."""
    if decimals != 5:
        return None
    v = np.asarray(values, np.float64)
    scale = 10.0 ** decimals
    k = np.rint(np.abs(v) * scale)  # = |rint(v x scale)|: rint is symmetric; exact integers
    if k.size and float(k.max()) >= 10 * scale:  # two or more integer digits: no room
        return None
    ip = np.floor(k / scale)  # exact: k / scale is never within an ulp of the next integer
    fp = (k - ip * scale).astype(np.int32)
    neg = (v < 0) & (k > 0)
    head = (ip + np.where(neg, 10.0, 0.0)).astype(np.int32)  # digit, + 10 when negative
    code = np.take(_frac_table_u64(decimals), fp)
    code |= np.take(_HEAD8, head)
    return code


# sign or NUL in byte 0, the integer digit in byte 1, '.' in byte 2: index digit (+10 if < 0)
_HEAD8 = np.array([(d + _ZERO) << 8 | ord(".") << 16 | (ord("-") if neg else 0)
                   for neg in (False, True) for d in range(10)], np.uint64)


def _frac_table_u64(decimals: int) -> np.ndarray:
    key = ("frac64", decimals)
    if key not in _tables:
        t = _frac_table(decimals).astype(np.uint64)
        _tables[key] = sum((t[:, j] << np.uint64(8 * (3 + j)) for j in range(decimals)),
                           np.zeros(len(t), np.uint64))  # bytes 3..7 of the packed value
    return _tables[key]


_INT_TABLE_DIGITS = 3
_FRAC_TABLE_DIGITS = 5
_tables: dict[tuple[str, int], np.ndarray] = {}


def _int_table() -> np.ndarray:
    """(1000, 3): the digits of 0..999, leading zeros (not the units digit) as NUL."""
    key = ("int", _INT_TABLE_DIGITS)
    if key not in _tables:
        n = 10 ** _INT_TABLE_DIGITS
        t = _digits(np.arange(n, dtype=np.int64), _INT_TABLE_DIGITS)
        lead = np.cumprod(t[:, :-1] == _ZERO, axis=1).astype(bool)
        t[:, :-1][lead] = 0
        _tables[key] = t
    return _tables[key]


def _frac_table(decimals: int) -> np.ndarray:
    """(10^d, d): the d decimals of 0..10^d-1, trailing zeros after the first as NUL."""
    key = ("frac", decimals)
    if key not in _tables:
        t = _digits(np.arange(10 ** decimals, dtype=np.int64), decimals)
        if decimals > 1:
            trail = np.cumprod(t[:, :0:-1] == _ZERO, axis=1)[:, ::-1].astype(bool)
            t[:, 1:][trail] = 0
        _tables[key] = t
    return _tables[key]


def fixed_fits(values: np.ndarray, decimals: int) -> bool:
    """Whether `fixed` is exact for these values (finite, k fits 2^53)."""
    v = np.asarray(values, np.float64)
    return bool(np.isfinite(v).all()) and (v.size == 0 or
                                           float(np.abs(v).max()) * 10.0 ** decimals < 2.0 ** 53)


def texts(items: Sequence[bytes]) -> Column:
    """Per-row byte strings (any lengths, no NUL inside) as one column."""
    arr = np.array(list(items), dtype=bytes)
    w = max(arr.dtype.itemsize, 1)
    return np.frombuffer(arr.astype(f"S{w}").tobytes(), np.uint8).reshape(len(arr), w)


def reprs(values: np.ndarray) -> Column:
    """Floats as Python's shortest repr (what json.dumps writes): exact round trip. Finite
    values only (json.dumps would write NaN/Infinity, not JSON)."""
    v = np.asarray(values, np.float64)
    # each distinct value once (timestamps repeat from episode to episode, idle hands' deltas
    # are zeros); distinct by bit pattern, so -0.0 keeps its sign
    bits, inverse = np.unique(v.reshape(-1).view(np.int64), return_inverse=True)
    col = texts([repr(x).encode() for x in bits.view(np.float64).tolist()])[inverse]
    return col.reshape(*v.shape, col.shape[-1])


def join(columns: Sequence[Column]) -> Column:
    """Columns side by side: one row of text per message."""
    return np.concatenate(columns, axis=1)


class Template:
    """A JSON document with holes: `json.dumps(doc)` split at the placeholder strings made by
    `hole(i)`. The constant text (keys, their order, constant values) is exactly what the
    reference dict gives; `fill` puts a column in each hole."""

    def __init__(self, doc: Any) -> None:
        text = json.dumps(doc, separators=(",", ":"))
        self.pieces: list[bytes] = []
        i = 0
        while True:
            mark = json.dumps(hole(i))
            at = text.find(mark)
            if at < 0:
                break
            self.pieces.append(text[:at].encode())
            text = text[at + len(mark):]
            i += 1
        self.pieces.append(text.encode())
        self.holes = i

    def fill(self, rows: int, columns: Sequence[Column]) -> list[Column]:
        if len(columns) != self.holes:
            raise ValueError(f"template has {self.holes} holes, got {len(columns)} columns")
        out: list[Column] = []
        for piece, col in zip(self.pieces, columns):
            if piece:
                out.append(const(piece, rows))
            out.append(col)
        if self.pieces[-1]:
            out.append(const(self.pieces[-1], rows))
        return out


def hole(i: int) -> str:
    """Placeholder string for hole `i` of a `Template` (its JSON form is what is replaced,
    quotes included)."""
    return f"<<dlo-hole-{i}>>"
