"""Size checks made before anything is decoded, so a hostile file is a bad recording, not a crash.

A 4 KB npz can declare a (10^6, 10^6) array, an HDF5 dataset a petabyte, a zip member a
gigabyte it does not hold, and a PNG 12000 x 12000 pixels: loading any of them first and checking
later raises MemoryError (which used to abort the whole run) or takes gigabytes. Every reader
checks the declared size here first: npy headers through `numpy.lib.format` (no data read), zip
members through their declared `file_size`, HDF5 datasets through shape and dtype, images through
Pillow's header-only `Image.open`. Limits are far above any real rope recording.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.ingest.errors import IngestError

MAX_IMAGE_PIXELS = 40_000_000  # 8K UHD is 33 Mpx; a 12000 x 12000 image (144 Mpx) is refused
MAX_NPZ_MEMBER_BYTES = 64 << 20  # one array of one tuple file (a state is 1.7 KB)
MAX_ARRAY_BYTES = 256 << 20  # a side array read whole (actions, rest frames, one frame's image)
MAX_NPY_HEADER = 10_000


def _mb(n: float) -> str:
    return f"{n / 2**20:,.0f} MiB" if n < 2**40 else f"{n / 2**40:,.0f} TiB"


def load_npz(path: Path, names: Iterable[str] | None = None,
             max_bytes: int = MAX_NPZ_MEMBER_BYTES) -> dict[str, np.ndarray]:
    """The arrays `names` (all when None) of an .npz, each size-checked before it is read.

    Members not asked for are never decompressed. Raises IngestError (reason `unreadable` or
    `too_large`) naming the file and the member.
    """
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile, ValueError, EOFError) as e:
        raise IngestError(f"cannot read npz: {e}", file=str(path), reason="unreadable") from None
    out: dict[str, np.ndarray] = {}
    with zf:
        members = {i.filename[:-4]: i for i in zf.infolist() if i.filename.endswith(".npy")}
        wanted = members if names is None else {n: members[n] for n in names if n in members}
        for name, info in wanted.items():
            where = f"{path}[{name}]"
            if info.file_size > max_bytes:
                raise IngestError(
                    f"member {name!r} declares {_mb(info.file_size)} uncompressed (limit "
                    f"{_mb(max_bytes)}): not a rope recording, refused before decompressing",
                    file=str(path), reason="too_large")
            try:
                with zf.open(info) as fp:
                    version = np.lib.format.read_magic(fp)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(
                            fp, max_header_size=MAX_NPY_HEADER)
                    else:
                        shape, _, dtype = np.lib.format.read_array_header_2_0(
                            fp, max_header_size=MAX_NPY_HEADER)
                declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if declared > max_bytes or declared > info.file_size:
                    raise IngestError(
                        f"member {name!r} declares shape {tuple(shape)} {dtype} "
                        f"({_mb(declared)}) but holds {info.file_size} bytes: refused before "
                        "loading", file=str(path), reason="too_large")
                with zf.open(info) as fp:
                    out[name] = np.lib.format.read_array(fp, allow_pickle=False)
            except IngestError:
                raise
            except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
                raise IngestError(f"cannot read {where}: {e}", file=str(path),
                                  reason="unreadable") from None
    return out


def load_npz_names(path: Path) -> list[str]:
    """The array names an .npz holds (for messages), read from its directory only."""
    try:
        with zipfile.ZipFile(path) as zf:
            return [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
    except (OSError, zipfile.BadZipFile, ValueError, EOFError):
        return []


def check_image_size(width: int, height: int, *, file: str, frame: int | None) -> None:
    if width * height > MAX_IMAGE_PIXELS:
        raise IngestError(
            f"image declares {width} x {height} pixels (> {MAX_IMAGE_PIXELS:,}): refused before "
            "decoding", file=file, frame=frame, reason="too_large")


def check_dataset(ds: Any, what: str, *, file: str, per_row: bool = False,
                  max_bytes: int = MAX_ARRAY_BYTES) -> None:
    """An HDF5 dataset (or one row of it, `per_row`) that fits `max_bytes`, from shape and dtype."""
    shape = tuple(int(n) for n in ds.shape)
    dims = shape[1:] if per_row else shape
    declared = int(np.prod(dims, dtype=object)) * int(np.dtype(ds.dtype).itemsize)
    if declared > max_bytes:
        scope = "one row of " if per_row else ""
        raise IngestError(
            f"{scope}{what} declares shape {shape} {ds.dtype} ({_mb(declared)}; limit "
            f"{_mb(max_bytes)}): refused before reading", file=file, reason="too_large")
