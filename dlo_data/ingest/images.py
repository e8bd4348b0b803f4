"""Decoding of colour and depth images (PNG/JPEG files or bytes) with errors that name the frame.

Colour becomes (H, W, 3) uint8 RGB; depth must be a single-channel 16-bit image of depth counts
(an 8-bit or colour image is not depth). Pillow does the decoding; a truncated or corrupt file is
an IngestError with reason `corrupt_image`, never a library traceback. The declared size is read
from the header and checked (`dlo_data.ingest.limits`) before a single pixel is decoded.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np

from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.limits import MAX_ARRAY_BYTES, check_image_size, read_regular


def _open(src: bytes | Path, file: str, frame: int | None):  # -> PIL.Image.Image
    """The image decoded, after its header's size was checked (`_header`)."""
    from PIL import Image

    img = _header(src, file, frame)
    try:
        img.load()  # decode now: a truncated file fails here, not later
        return img
    except Image.DecompressionBombError as e:
        raise IngestError(f"image refused before decoding: {e}", file=file, frame=frame,
                          reason="too_large") from None
    except (OSError, ValueError, SyntaxError) as e:
        raise IngestError(f"corrupt image: {e}", file=file, frame=frame,
                          reason="corrupt_image") from None


def _read(src: bytes | Path, file: str, frame: int | None) -> bytes | Path:
    """The file's bytes, read once (header check and decoding both use them)."""
    if isinstance(src, (bytes, bytearray, memoryview)):
        return src
    try:  # a regular file of bounded size only: a FIFO or /dev/zero named like a frame is refused
        return read_regular(Path(src), max_bytes=MAX_ARRAY_BYTES, frame=frame)
    except FileNotFoundError:
        raise IngestError("image file is missing", file=file, frame=frame,
                          reason="missing_image") from None
    except OSError:
        return src  # unreadable: Pillow names what is wrong


def _header(src: bytes | Path, file: str, frame: int | None):  # -> PIL.Image.Image, unloaded
    """The image's header only (format, mode, size), its size checked against our limit."""
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError:  # pragma: no cover - pillow ships with the ingest extra
        raise IngestError("reading images needs Pillow: pip install pillow", file=file,
                          frame=frame, reason="missing_dependency") from None

    try:
        with warnings.catch_warnings():  # the size is checked below, against our own limit
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(src) if isinstance(src, (bytes, bytearray, memoryview))
                             else src)
        check_image_size(*img.size, file=file, frame=frame)
        return img
    except Image.DecompressionBombError as e:
        raise IngestError(f"image refused before decoding: {e}", file=file, frame=frame,
                          reason="too_large") from None
    except FileNotFoundError:
        raise IngestError("image file is missing", file=file, frame=frame,
                          reason="missing_image") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise IngestError(f"corrupt image: {e}", file=file, frame=frame,
                          reason="corrupt_image") from None


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_ihdr(data: bytes | Path) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk, None if `data` is not
    PNG bytes that start with a well-formed IHDR (Pillow then reads the header).

    24 bytes read in place of opening the file with Pillow (~0.3 ms an image, a few per cent of
    ingest's time per frame); the size is checked against the limit all the same."""
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) < 33:
        return None
    head = bytes(data[:33])
    if head[:8] != _PNG_SIGNATURE or head[8:16] != b"\x00\x00\x00\rIHDR":
        return None
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if width == 0 or height == 0:
        return None
    return width, height, head[24], head[25]


def _fast_png(data: bytes | Path, depth: bool, file: str, frame: int | None
              ) -> np.ndarray | None:
    """Pixels of an 8-bit RGB (or 16-bit grey, `depth`) PNG decoded without Pillow, else None.

    Decoding the two PNGs of a frame is the largest share of ingest after perception (issue 22:
    >= 30 frames/s/core through ingest). First libdeflate + NumPy row unfiltering
    (`png_rows`, ~40 % less CPU than libspng on 640x480 sensor frames), then libspng/OpenCV.
    A damaged file (a bad chunk CRC, a broken zlib stream, ...) is a `corrupt_image` error
    naming the file. Any other doubt (another format, a missing library, a mis-sized decode)
    returns None and Pillow decodes. EXIF orientation is ignored, as by Pillow.
    """
    from dlo_data.ingest import png_rows

    ihdr = _png_ihdr(data)
    if ihdr is None:
        return None
    width, height, bits, ctype = ihdr
    check_image_size(width, height, file=file, frame=frame)
    if (bits, ctype) != ((16, 0) if depth else (8, 2)):  # 16-bit grey / 8-bit RGB only
        return None
    data = bytes(data)
    try:
        arr = png_rows.decode(data, _library_png)
        if arr is None:
            png_rows.chunks(data)  # libspng reads a damaged IDAT chunk as good: CRCs first
            arr = _library_png(data, depth)
    except png_rows.DamagedPNG as e:
        raise IngestError(f"corrupt image: {e}", file=file, frame=frame,
                          reason="corrupt_image") from None
    if arr is None or arr.shape[:2] != (height, width):
        return None
    return arr


def _library_png(data: bytes, depth: bool) -> np.ndarray | None:
    """A PNG decoded by libspng (RGB) or OpenCV's libpng: (H, W, 3) uint8 RGB, or (H, W)
    uint16 when `depth`; None without the library, on a failed decode or another format."""
    if not depth:
        arr = _spng_rgb(data)
        if arr is not None:
            return arr
    try:
        import cv2
    except ImportError:
        return None
    buf = np.frombuffer(data, np.uint8)
    if depth:
        arr = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        if arr is None or arr.dtype != np.uint16 or arr.ndim != 2:
            return None
        return arr
    rgb_flag = getattr(cv2, "IMREAD_COLOR_RGB", None)  # OpenCV >= 4.10: no BGR swap pass
    flags = (rgb_flag if rgb_flag is not None else cv2.IMREAD_COLOR) | \
        cv2.IMREAD_IGNORE_ORIENTATION
    arr = cv2.imdecode(buf, flags)
    if arr is None or arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        return None
    if rgb_flag is None:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    return arr


def _spng_rgb(data: bytes) -> np.ndarray | None:
    """An 8-bit RGB PNG decoded by libspng (pyspng), ~35 % less CPU than OpenCV's libpng on
    640x480 sensor frames; None without pyspng or on any doubt (OpenCV or Pillow then decode)."""
    try:
        import pyspng
    except ImportError:
        return None
    try:
        arr = pyspng.load(data)
    except Exception:  # noqa: BLE001 - a corrupt file: Pillow names it
        return None
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        return None
    return arr


def decode_color(src: bytes | Path, *, file: str, frame: int | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour image; palette/alpha/grey are converted to RGB."""
    data = _read(src, file, frame)
    fast = _fast_png(data, False, file, frame)
    if fast is not None:
        return fast
    img = _open(data, file, frame)
    if img.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        raise IngestError(f"colour image is a {img.mode} (depth-like) image, expected RGB",
                          file=file, frame=frame, reason="bad_image")
    if img.mode != "RGB":
        img = img.convert("RGB")
    return np.asarray(img, dtype=np.uint8)


def decode_depth(src: bytes | Path, *, file: str, frame: int | None = None) -> np.ndarray:
    """(H, W) uint16 depth counts of a 16-bit single-channel PNG."""
    data = _read(src, file, frame)
    fast = _fast_png(data, True, file, frame)
    if fast is not None:
        return fast
    img = _open(data, file, frame)
    if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise IngestError(
            f"depth image has mode {img.mode}; expected a 16-bit single-channel PNG of depth "
            "counts (8-bit or colour images are not depth)",
            file=file, frame=frame, reason="bad_depth",
        )
    arr = np.asarray(img)
    if arr.dtype != np.uint16:
        if arr.size and (arr.min() < 0 or arr.max() > 65535):
            raise IngestError("depth values do not fit 16 bits", file=file, frame=frame,
                              reason="bad_depth")
        arr = arr.astype(np.uint16)
    return arr


def encode_png(arr: np.ndarray, compress_level: int = 1) -> bytes:
    """PNG bytes of an RGB uint8 or a 16-bit depth array (used by tests and converters).

    Level 1 is ~10x faster than Pillow's default on noisy sensor images for ~10 % more bytes.
    """
    from PIL import Image

    buf = io.BytesIO()
    img = Image.fromarray(arr if arr.dtype == np.uint16 else np.asarray(arr, dtype=np.uint8))
    img.save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()


def encode_jpeg(arr: np.ndarray, quality: int = 95) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(arr, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
