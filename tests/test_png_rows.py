"""libdeflate + NumPy PNG decoding (`dlo_data.ingest.png_rows`) returns exactly what the PNG
libraries return, for every filter type and mix, and refuses what a decoder would refuse."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest

pytest.importorskip("deflate")
cv2 = pytest.importorskip("cv2")

from dlo_data.ingest import images, png_rows  # noqa: E402
from dlo_data.ingest.errors import IngestError  # noqa: E402


def _paeth(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    a, b, c = (x.astype(np.int16) for x in (a, b, c))
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c)).astype(np.uint8)


def _filtered(img: np.ndarray, filters: list[int]) -> bytes:
    """PNG scanlines of `img` (H, W, lanes) bytes, row r filtered by filters[r] (the PNG
    specification's filters, written here independently of the decoder under test)."""
    h, w, lanes = img.shape
    flat = img.reshape(h, w * lanes)
    out = []
    for r, f in enumerate(filters):
        x = flat[r]
        up = flat[r - 1] if r else np.zeros_like(x)
        left = np.concatenate([np.zeros(lanes, np.uint8), x[:-lanes]])
        upleft = np.concatenate([np.zeros(lanes, np.uint8), up[:-lanes]])
        pred = {0: np.zeros_like(x), 1: left, 2: up,
                3: ((left.astype(np.uint16) + up) // 2).astype(np.uint8),
                4: _paeth(left, up, upleft)}[f]
        out.append(bytes([f]) + (x - pred).astype(np.uint8).tobytes())
    return b"".join(out)


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(
        ">I", zlib.crc32(body, zlib.crc32(kind)))


def _png(img: np.ndarray, filters: list[int], idat_parts: int = 1) -> bytes:
    depth = img.dtype == np.uint16
    h, w = img.shape[:2]
    lanes = img.astype(">u2").view(np.uint8).reshape(h, w, 2) if depth else img
    z = zlib.compress(_filtered(lanes, filters), 6)
    cut = np.linspace(0, len(z), idat_parts + 1).astype(int)
    ihdr = struct.pack(">IIBBBBB", w, h, 16 if depth else 8, 0 if depth else 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"tEXt", b"k\0v")
            + b"".join(_chunk(b"IDAT", z[a:b]) for a, b in zip(cut[:-1], cut[1:]))
            + _chunk(b"IEND", b""))


def _image(depth: bool, h: int = 37, w: int = 53, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if depth:  # a smooth surface plus noise, like depth counts, the full 16 bits used
        base = np.add.outer(np.arange(h) * 300, np.arange(w) * 7) + 20000
        return (base + rng.integers(0, 4000, (h, w))).astype(np.uint16)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _pillow(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)))


MIXES = {
    "none": [0], "sub": [1], "up": [2], "average": [3], "paeth": [4],
    "sub-up": [1, 2, 2, 1, 2], "paeth-up": [4, 2, 2, 1], "average-run": [1, 3, 3, 4, 2, 0],
    "random": None,
}


@pytest.mark.parametrize("depth", [False, True], ids=["rgb8", "grey16"])
@pytest.mark.parametrize("mix", list(MIXES))
def test_every_filter_mix_decodes_as_pillow_does(depth, mix):
    img = _image(depth)
    h = img.shape[0]
    pattern = MIXES[mix]
    filters = (np.random.default_rng(1).integers(0, 5, h).tolist() if pattern is None
               else [pattern[r % len(pattern)] for r in range(h)])
    data = _png(img, filters, idat_parts=3)
    got = png_rows.decode(data, images._library_png)
    assert got is not None
    assert got.dtype == img.dtype and got.shape == img.shape
    np.testing.assert_array_equal(got, img)
    np.testing.assert_array_equal(got, _pillow(data))


def test_paeth_rows_go_to_the_library_and_only_they():
    img = _image(False)
    filters = [1] * 10 + [4, 4, 2] + [1] * 24
    seen = []

    def library(data, depth):
        seen.append(_pillow(data).shape[0])
        return images._library_png(data, depth)

    np.testing.assert_array_equal(png_rows.decode(_png(img, filters), library), img)
    assert seen == [4]  # the row above + the Paeth run up to the next Sub row
    seen.clear()
    filters = [2, 4, 1, 2, 2, 3, 2, 0] + [1] * 20 + [4] * 9
    np.testing.assert_array_equal(png_rows.decode(_png(img, filters), library), img)
    assert seen == [(1 + 1) + (1 + 2) + (1 + 9)]  # all runs of an image in one decode


def test_row_sums_stay_exact_past_the_int32_range():
    """Sub rows of a large frame are summed in blocks of rows (the integral image is int32)."""
    rows = np.random.default_rng(5).integers(0, 256, (2200, 4000, 3), dtype=np.uint8)
    assert rows.shape[0] * rows.shape[1] * 255 > 2**31  # one integral image would overflow
    np.testing.assert_array_equal(png_rows._row_sums(rows),
                                  np.cumsum(rows, axis=1, dtype=np.uint8))


def test_real_encoders_output_matches_the_libraries():
    """Pillow's adaptive filters and OpenCV's Sub rows, on a sensor-like frame."""
    from PIL import Image

    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:120, 0:160]
    rgb = np.clip(np.stack([x + y, 2 * x, 200 - y], -1) + rng.normal(0, 4, (120, 160, 3)),
                  0, 255).astype(np.uint8)
    depth = (30000 + 20 * y + rng.integers(0, 30, (120, 160))).astype(np.uint16)
    for level in (0, 1, 6, 9):
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="PNG", compress_level=level)
        np.testing.assert_array_equal(png_rows.decode(buf.getvalue(), images._library_png), rgb)
        buf = io.BytesIO()
        Image.fromarray(depth).save(buf, format="PNG", compress_level=level)
        np.testing.assert_array_equal(png_rows.decode(buf.getvalue(), images._library_png),
                                      depth)
    ok, enc = cv2.imencode(".png", rgb[..., ::-1])
    np.testing.assert_array_equal(png_rows.decode(enc.tobytes(), images._library_png), rgb)
    ok, enc = cv2.imencode(".png", depth)
    np.testing.assert_array_equal(png_rows.decode(enc.tobytes(), images._library_png), depth)


def _damaged(data: bytes, how: str) -> bytes:
    b = bytearray(data)
    start = data.index(b"IDAT")
    if how == "idat_byte":  # a flipped bit inside the compressed stream
        b[start + 40] ^= 0x10
    elif how == "crc":  # the IHDR chunk's CRC
        b[29] ^= 0xFF
    elif how == "truncated":
        return bytes(b[: start + 60])
    elif how == "no_iend":
        return bytes(b[: data.index(b"IEND") - 4])
    elif how == "filter_type":  # a valid stream whose row says filter 7
        img = _image(False, 8, 8)
        raw = bytearray(_filtered(img, [1] * 8))
        raw[(1 + 24) * 3] = 7
        z = zlib.compress(bytes(raw))
        ihdr = struct.pack(">IIBBBBB", 8, 8, 8, 2, 0, 0, 0)
        return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", z)
                + _chunk(b"IEND", b""))
    elif how == "short_stream":  # a valid zlib stream of fewer rows than IHDR declares
        img = _image(False, 8, 8)
        z = zlib.compress(_filtered(img, [1] * 7))
        ihdr = struct.pack(">IIBBBBB", 8, 8, 8, 2, 0, 0, 0)
        return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", z)
                + _chunk(b"IEND", b""))
    return bytes(b)


@pytest.mark.parametrize("how", ["idat_byte", "crc", "truncated", "no_iend", "filter_type",
                                 "short_stream"])
def test_damage_is_never_returned_as_pixels(how):
    """png_rows refuses every kind of damage, and decode_color names the file as corrupt."""
    data = _damaged(_png(_image(False, 64, 64), [1, 2, 4, 3] * 16), how)
    with pytest.raises(png_rows.DamagedPNG):
        png_rows.decode(data, images._library_png)
    with pytest.raises(IngestError, match=r"f\.png, frame 3: corrupt image"):
        images.decode_color(data, file="f.png", frame=3)


def test_a_damaged_idat_is_refused_on_the_library_path_too(monkeypatch):
    """Without libdeflate the libraries decode; libspng returns other pixels for an IDAT whose
    CRC fails, so the chunks are checked first (the damage below was read as good before)."""
    data = _damaged(_png(_image(False, 64, 64), [1, 2, 4, 3] * 16), "idat_byte")
    monkeypatch.setattr(png_rows, "decode", lambda data, library: None)
    with pytest.raises(IngestError, match="corrupt image: 'IDAT' chunk fails its CRC-32"):
        images.decode_color(data, file="f.png", frame=3)
    good = _png(_image(False, 64, 64), [1, 2, 4, 3] * 16)
    np.testing.assert_array_equal(images.decode_color(good, file="f.png"), _image(False, 64, 64))


def test_interlaced_and_other_formats_are_left_to_the_libraries():
    from PIL import Image

    grey8 = io.BytesIO()
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(grey8, format="PNG")
    assert png_rows.decode(grey8.getvalue(), images._library_png) is None
    rgba = io.BytesIO()
    Image.fromarray(np.zeros((4, 4, 4), np.uint8)).save(rgba, format="PNG")
    assert png_rows.decode(rgba.getvalue(), images._library_png) is None
    data = bytearray(_png(_image(False, 16, 16), [1] * 16))
    data[28] = 1  # IHDR's interlace method: Adam7 (Pillow writes none), its CRC redone
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    assert png_rows.decode(bytes(data), images._library_png) is None
