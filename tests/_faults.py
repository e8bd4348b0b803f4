"""A Python-level storage fault injector for the tests (issue 33).

`inject("fsync", at=3, code=errno.EIO)` makes the third call of `os.fsync` from then on raise
`OSError(EIO)` (or, with `code=KILL`, SIGKILL the process there); `count()` counts the calls of
a clean run, so a test can fail every single call position in turn. Only what goes through
`os.<name>` is seen (the store's own writes, renames, fsyncs and removals, shutil.rmtree's
unlinks); pyarrow's C++ writes are not, which is why the store's small files are written with
`os.write`.
"""

from __future__ import annotations

import errno
import os
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

FUNCTIONS = ("write", "fsync", "replace", "rename", "unlink")
KILL = -9  # `code` that SIGKILLs the process at the call instead of raising
CODES = (errno.ENOSPC, errno.EIO)


@dataclass
class Calls:
    """How often each patched function was called, and whether the fault fired."""

    counts: dict[str, int] = field(default_factory=dict)
    fired: bool = False


@contextmanager
def inject(name: str | None = None, at: int = 0, code: int = errno.EIO) -> Iterator[Calls]:
    """Patch every function of FUNCTIONS to count its calls; `name`'s `at`-th call fails."""
    calls = Calls({n: 0 for n in FUNCTIONS})
    originals: dict[str, Callable[..., Any]] = {n: getattr(os, n) for n in FUNCTIONS}

    def wrap(n: str) -> Callable[..., Any]:
        real = originals[n]

        def patched(*args: Any, **kwargs: Any) -> Any:
            calls.counts[n] += 1
            if n == name and calls.counts[n] == at:
                calls.fired = True
                if code == KILL:
                    os.kill(os.getpid(), signal.SIGKILL)
                target = args[0] if args and isinstance(args[0], (str, os.PathLike)) else None
                raise OSError(code, os.strerror(code), target)
            return real(*args, **kwargs)

        return patched

    for n in FUNCTIONS:
        setattr(os, n, wrap(n))
    try:
        yield calls
    finally:
        for n, f in originals.items():
            setattr(os, n, f)


def count(run: Callable[[], object]) -> dict[str, int]:
    """The calls of each function a clean `run()` makes."""
    with inject() as calls:
        run()
    return dict(calls.counts)
