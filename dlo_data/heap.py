"""Keep freed large buffers in the process heap instead of handing them back to the kernel.

One setting for every path that allocates and frees buffers of a few MB over and over.
Perception: every frame allocates a few dozen image-sized arrays (decoded colour and depth,
Lab, distance maps, masks), each 0.3-4 MB; glibc serves blocks that large by mmap and returns
them on free, so the next frame faults every page in again: ~1,000 page faults and ~3 ms of
system time a 640x480 frame through ingest, a tenth of its CPU. The bulk checks (`validate`,
`verify`, `release`) work in cache-sized numpy chunks the same way: 0.75 of 3.3 CPU-s of
`validate --no-mcap` on 2,000 episodes was that system time. With the mmap threshold raised to
64 MiB and the trim threshold to 256 MiB the same blocks are reused from the heap (~30 faults
a frame); the process keeps at most that much freed memory. Only glibc has `mallopt`;
elsewhere this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 64 << 20
TRIM_THRESHOLD_BYTES = 256 << 20
_done = False


def keep_freed_memory() -> bool:
    """Set the two thresholds once per process; True if glibc took them."""
    global _done
    if _done or not sys.platform.startswith("linux"):
        return _done
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return _done
