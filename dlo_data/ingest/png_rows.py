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

    def chunk(kind: bytes, body: bytes | bytearray) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(
            ">I", deflate.crc32(body, deflate.crc32(kind)))

    ihdr = struct.pack(">IIBBBBB", width, rows.shape[0], bits, ctype, 0, 0, 0)
    return (_SIGNATURE + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", deflate.zlib_compress(rows.tobytes(), 0)) + chunk(b"IEND", b""))


def _library_rows(runs: list[tuple[np.ndarray, np.ndarray]], width: int, bits: int,
                  ctype: int, library: LibraryDecode) -> list[np.ndarray] | None:
    """Runs of filtered rows (Average/Paeth among them) undone by the PNG library in one call.

    Each run is given with `prev`, the reconstructed row above it. The PNG decoded stacks, per
    run, `prev` as an unfiltered row and then the run's rows: every run starts afresh from its
    own unfiltered row, so one decode serves all runs of an image (one call costs ~0.1 ms).
    """
    lanes = _LANES[(bits, ctype)]
    blocks = []
    for prev, raw in runs:
        first = np.zeros((1, raw.shape[1]), np.uint8)
        first[0, 1:] = prev.reshape(-1)
        blocks += [first, raw]
    stacked = np.concatenate(blocks)
    arr = library(_png(width, stacked, bits, ctype), bits == 16)
    if arr is None or arr.shape[:2] != (stacked.shape[0], width):
        return None
    if bits == 16:  # native uint16 back to the PNG's big-endian bytes
        arr = np.ascontiguousarray(arr, dtype=">u2").view(np.uint8)
    arr = arr.reshape(-1, width, lanes)
    out, at = [], 0
    for _, raw in runs:
        out.append(arr[at + 1:at + 1 + raw.shape[0]])
        at += 1 + raw.shape[0]
    return out


def _row_sums(rows: np.ndarray) -> np.ndarray:
    """Running sums along each row per byte lane, modulo 256 (PNG's Sub filter undone), from
    OpenCV integral images: exact in int32 for blocks of rows whose total stays < 2**31."""
    import cv2

    h, w = rows.shape[:2]
    step = max(1, (2**31 - 1) // (255 * w + 1))
    if h <= step:
        integral = cv2.integral(rows, sdepth=cv2.CV_32S)
        return np.subtract(integral[1:, 1:], integral[:-1, 1:]).astype(np.uint8)
    return np.concatenate([_row_sums(rows[a:a + step]) for a in range(0, h, step)])


def unfilter(raw: np.ndarray, width: int, bits: int, ctype: int, library: LibraryDecode
             ) -> np.ndarray | None:
    """Reconstructed bytes (H, W, lanes) of PNG scanlines `raw` (H, 1 + W * lanes), or None
    when the library refused the rows handed to it; DamagedPNG for an unknown filter type.

    Sub and None rows need nothing above them; an Up row needs the reconstructed row above;
    an Average/Paeth row starts a run, up to the next Sub/None row, that the library undoes.
    The Up rows before a segment's first Average/Paeth row are added first, so every run's row
    above is known and all runs go to the library together.
    """
    lanes = _LANES[(bits, ctype)]
    h = raw.shape[0]
    filt = raw[:, 0]
    if int(filt.max(initial=0)) > 4:
        raise DamagedPNG(f"row filter type {int(filt.max())} (PNG has 0-4)")
    data = raw[:, 1:].reshape(h, width, lanes)
    sub = filt == 1
    if sub.all():
        return _row_sums(data)
    out = np.empty_like(data)
    if sub.any():
        out[sub] = _row_sums(np.ascontiguousarray(data[sub]))
    plain = filt == 0
    if plain.any():
        out[plain] = data[plain]
    kinds = filt.tolist()
    add = np.add
    runs: list[tuple[int, int]] = []
    r = 0
    while r < h:
        f = kinds[r]
        if f == 2:
            if r == 0:
                out[0] = data[0]
            else:
                add(data[r], out[r - 1], out=out[r])
            r += 1
        elif f >= 3:  # an Average/Paeth row: the run to the next Sub/None row
            end = r + 1
            while end < h and kinds[end] >= 2:
                end += 1
            runs.append((r, end))
            r = end
        else:
            r += 1
    if runs:
        zero = np.zeros((width, lanes), np.uint8)
        done = _library_rows([(out[a - 1] if a else zero, raw[a:e]) for a, e in runs],
                             width, bits, ctype, library)
        if done is None:
            return None
        for (a, e), rows in zip(runs, done):
            out[a:e] = rows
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
