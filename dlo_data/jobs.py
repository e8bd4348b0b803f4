"""Work spread over processes (`--jobs`): how many by default, and an ordered map over them.

`release`, `verify` and `validate` cut their work into independent units (a shard to write, a
shard to check, a file to hash) and hand them here. Results always come back in the order of
the units, whatever finished first, so every report and every written byte is the same for any
number of processes; one process runs the units in order without a pool at all.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from dlo_data.errors import DloDataError

T = TypeVar("T")
MAX_DEFAULT_JOBS = 8  # each process holds one decoded shard (~0.5 GiB): bounded by default


def cpu_count() -> int:
    """CPUs this process may run on (the affinity mask, e.g. a container's limit)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def default_jobs() -> int:
    """One process per usable CPU, at most `MAX_DEFAULT_JOBS` (memory stays bounded)."""
    return min(cpu_count(), MAX_DEFAULT_JOBS)


def resolve_jobs(jobs: int | None) -> int:
    """`None` or 0: the default; otherwise the number given (at least 1)."""
    return default_jobs() if not jobs else max(1, int(jobs))


@dataclass
class _Raised:
    """A `DloDataError` raised in a worker, carried back with its fields (file, episode, step)
    intact; plain pickling of the exception would keep only its formatted text."""

    cls: type[DloDataError]
    reason: str
    file: str | None
    episode: int | None
    step: int | None


def _call(fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    try:
        return fn(*args)
    except DloDataError as exc:
        return _Raised(type(exc), exc.reason, exc.file, exc.episode, exc.step)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def die_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when the process that started it dies.

    A SIGKILLed `release` otherwise leaves its workers behind for good: forked, they hold both
    ends of the pool's pipes, so they never read EOF and wait on the queue forever; spawned
    (`ingest --workers`), they and the resource tracker stayed > 15 minutes holding the
    caller's stdout/stderr. On Linux
    the kernel signals them at once (PR_SET_PDEATHSIG); elsewhere a thread checks the parent
    twice a second. A worker a fork server started (another parent from the start) is left
    as it is; one whose parent died before this ran (a spawned worker still starting up when
    its ingest was killed: it had been reparented, and was taken for a fork server's and kept
    waiting forever, issue 33's re-run) ends at once."""
    if os.getppid() != parent:
        if not _pid_alive(parent):
            os._exit(1)
        return
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, signal.SIGKILL, 0, 0, 0) != 0:  # 1 = PR_SET_PDEATHSIG
            raise OSError(ctypes.get_errno(), "prctl")
    except (OSError, AttributeError):
        import threading
        import time

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(0.5)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:  # it died after the check above, before the signal was asked for
        os._exit(1)


def ordered_map(fn: Callable[..., T], calls: Sequence[tuple[Any, ...]], jobs: int) -> list[T]:
    """`[fn(*args) for args in calls]`, in `jobs` processes when that is > 1 (in order).

    The first `DloDataError` (in call order) is raised again in the caller as the same class
    with the same fields; any other exception propagates as the pool raises it. Either way
    the calls not yet started are dropped and the running ones finished before it is raised.
    """
    if jobs <= 1 or len(calls) <= 1:
        return [fn(*args) for args in calls]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=min(jobs, len(calls)), initializer=die_with_parent,
                             initargs=(os.getpid(),)) as pool:
        futures = [pool.submit(_call, fn, args) for args in calls]
        out = []
        try:
            for f in futures:
                r = f.result()
                if isinstance(r, _Raised):
                    raise _rebuilt(r)
                out.append(r)
        except BaseException:
            for g in futures:  # nothing more starts; leaving the pool waits for the running
                g.cancel()  # ones, so no worker still writes when the caller cleans up
            raise
    return out


def _rebuilt(r: _Raised) -> DloDataError:
    try:
        return r.cls(r.reason, file=r.file, episode=r.episode, step=r.step)
    except TypeError:  # a subclass with a constructor of its own: the base class says it
        return DloDataError(r.reason, file=r.file, episode=r.episode, step=r.step)
