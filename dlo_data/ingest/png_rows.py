"""PNG frames decoded by libdeflate + NumPy row unfiltering: ~40 % less CPU than libspng/libpng.

Why: decoding the colour and depth PNGs of an RGB-D frame was over a third of `dlo-data ingest`'s
time per 640x480 frame (issue 22 asks >= 30 frames/s per core), and nearly all of it is zlib's
inflate. libdeflate (the `deflate` package, in the `ingest` extra) inflates a whole IDAT stream
2-3x faster. PNG's per-row filters are then undone here: `None` rows are copied, `Sub` rows (each
byte plus the one a pixel to its left, so a running sum along the row) for all rows at once from
one OpenCV integral image, `Up` rows by one vector add onto the row above. `Average` and `Paeth`
rows have a per-pixel dependency NumPy cannot vectorise; each run of them is handed, with the
already reconstructed row above, to the PNG library as a small uncompressed PNG, so the library's
own code undoes exactly those rows.

Only the formats ingest reads take this path: non-interlaced 8-bit RGB (colour) and 16-bit grey
(depth). Everything is checked as a PNG decoder checks it (chunk bounds, every chunk's CRC-32,
the zlib stream's Adler-32, the exact decompressed size, filter types): a damaged file raises
`DamagedPNG`, which ingest reports as a corrupt image naming the file. Another format, or a
missing library, returns None and the library decoders take the file. The result
is the same array libspng, libpng and Pillow return (tests compare them on many filter mixes).
"""

from __future__ import annotations

import struct
from collections.abc import Callable

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# (bit depth, colour type) -> bytes a pixel: 8-bit RGB and 16-bit grey only
_LANES = {(8, 2): 3, (16, 0): 2}

# The PNG library decoder of a small, whole PNG: (bytes, depth?) -> pixels or None
LibraryDecode = Callable[[bytes, bool], "np.ndarray | None"]


class DamagedPNG(ValueError):
    """PNG bytes a careful decoder refuses: a chunk out of bounds or failing its CRC-32, no
    IEND, an inflate error or Adler-32 mismatch, a wrong decompressed size, a bad filter type."""


def _crc32() -> Callable[..., int]:
    try:  # libdeflate's CRC-32 is ~10x zlib's
        import deflate

        return deflate.crc32
    except ImportError:
        import zlib

        return zlib.crc32


def chunks(data: bytes) -> tuple[bytes, list[memoryview]]:
    """(IHDR payload, IDAT payloads) of PNG bytes with every chunk's bounds and CRC-32 checked.

    Also run before the libraries decode a PNG: libspng (pyspng) returns the pixels of an IDAT
    chunk whose bytes and CRC disagree without a word, so a damaged frame would be read as good.
    """
    crc32 = _crc32()
    view = memoryview(data)
    pos, n = 8, len(data)
    ihdr: bytes | None = None
    idat: list[memoryview] = []
    while pos + 12 <= n:
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > n:
            raise DamagedPNG(f"{kind.decode('latin-1')!r} chunk runs past the end of the file")
        body = view[pos + 8:end - 4]
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if crc32(body, crc32(kind)) != crc:
            raise DamagedPNG(f"{kind.decode('latin-1')!r} chunk fails its CRC-32")
        if kind == b"IHDR":
            ihdr = bytes(body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            if ihdr is None or not idat:
                raise DamagedPNG("no IHDR or IDAT chunk before IEND")
            return ihdr, idat
        pos = end
    raise DamagedPNG("truncated: no IEND chunk")


def _png(width: int, rows: np.ndarray, bits: int, ctype: int) -> bytes:
    """A whole PNG of filtered `rows` (each with its filter byte), stored uncompressed."""
    import deflate

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(
            ">I", deflate.crc32(body, deflate.crc32(kind)))

    ihdr = struct.pack(">IIBBBBB", width, rows.shape[0], bits, ctype, 0, 0, 0)
    return (_SIGNATURE + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", deflate.zlib_compress(rows.tobytes(), 0)) + chunk(b"IEND", b""))


def _library_rows(prev: np.ndarray, raw: np.ndarray, width: int, bits: int, ctype: int,
                  library: LibraryDecode) -> np.ndarray | None:
    """Filtered rows `raw` (Average/Paeth among them) undone by the PNG library: decoded as a
    PNG whose first row is `prev`, the reconstructed row above them, unfiltered."""
    lanes = _LANES[(bits, ctype)]
    first = np.zeros((1, raw.shape[1]), np.uint8)
    first[0, 1:] = prev.reshape(-1)
    arr = library(_png(width, np.concatenate([first, raw]), bits, ctype), bits == 16)
    k = raw.shape[0]
    if arr is None or arr.shape[:2] != (k + 1, width):
        return None
    if bits == 16:  # native uint16 back to the PNG's big-endian bytes
        return np.ascontiguousarray(arr[1:], dtype=">u2").view(np.uint8).reshape(k, width, lanes)
    return arr[1:].reshape(k, width, lanes)


def unfilter(raw: np.ndarray, width: int, bits: int, ctype: int, library: LibraryDecode
             ) -> np.ndarray | None:
    """Reconstructed bytes (H, W, lanes) of PNG scanlines `raw` (H, 1 + W * lanes), or None
    when the library refused the rows handed to it; DamagedPNG for an unknown filter type."""
    import cv2

    lanes = _LANES[(bits, ctype)]
    h = raw.shape[0]
    filt = raw[:, 0]
    if int(filt.max(initial=0)) > 4:
        raise DamagedPNG(f"row filter type {int(filt.max())} (PNG has 0-4)")
    data = raw[:, 1:].reshape(h, width, lanes)
    out = np.empty_like(data)
    sub = filt == 1
    if sub.any():
        rows = data if sub.all() else np.ascontiguousarray(data[sub])
        # running sums along each row, per byte lane, from one integral image: exact in int32
        # (<= 480 x 640 x 255 at 640x480) and wrapped to bytes as PNG's modulo-256 sums are
        integral = cv2.integral(rows, sdepth=cv2.CV_32S)
        sums = np.subtract(integral[1:, 1:], integral[:-1, 1:]).astype(np.uint8)
        if rows is data:
            out = sums
        else:
            out[sub] = sums
    plain = filt == 0
    if plain.any():
        out[plain] = data[plain]
    later = np.flatnonzero(filt >= 2).tolist()  # rows that need the row above, in order
    k = 0
    while k < len(later):
        r = later[k]
        if filt[r] == 2:
            if r == 0:
                out[0] = data[0]
            else:
                np.add(data[r], out[r - 1], out=out[r])
            k += 1
            continue
        # an Average/Paeth row: it and the rows after it up to the next Sub/None row
        end = r + 1
        while end < h and filt[end] >= 2:
            end += 1
        prev = out[r - 1] if r else np.zeros((width, lanes), np.uint8)
        rows = _library_rows(prev, raw[r:end], width, bits, ctype, library)
        if rows is None:
            return None
        out[r:end] = rows
        while k < len(later) and later[k] < end:
            k += 1
    return out


def decode(data: bytes, library: LibraryDecode) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB or (H, W) uint16 of a non-interlaced 8-bit RGB / 16-bit grey PNG;
    None for another format or without libdeflate/OpenCV (the libraries then decode it);
    DamagedPNG for anything a careful decoder refuses."""
    try:
        import cv2  # noqa: F401 - the integral image
        import deflate
    except ImportError:
        return None
    ihdr, idat = chunks(data)
    if len(ihdr) != 13:
        raise DamagedPNG(f"IHDR chunk of {len(ihdr)} bytes (13 expected)")
    width, height, bits, ctype, compression, filtering, interlace = struct.unpack(
        ">IIBBBBB", ihdr)
    lanes = _LANES.get((bits, ctype))
    if lanes is None or (compression, filtering, interlace) != (0, 0, 0) or not width:
        return None
    size = height * (1 + width * lanes)
    stream = idat[0] if len(idat) == 1 else b"".join(idat)
    try:  # the exact size is given: a longer stream fails, a shorter one is caught below
        raw = deflate.zlib_decompress(stream, size)  # also checks the stream's Adler-32
    except deflate.DeflateError:
        raise DamagedPNG("image data do not inflate (damaged zlib stream)") from None
    if len(raw) != size:
        raise DamagedPNG(f"image data inflate to {len(raw)} bytes, {size} expected")
    out = unfilter(np.frombuffer(raw, np.uint8).reshape(height, -1), width, bits, ctype,
                   library)
    if out is None:
        return None
    if bits == 16:
        return out.reshape(height, width * 2).view(">u2").astype(np.uint16)
    return out
