"""Ctrl-C and SIGTERM for `dlo-data generate`: stop within seconds, keep every finished episode.

Why not Python's default KeyboardInterrupt. The exception is raised wherever the main thread
happens to be when it next runs Python code: inside a Warp array's `__del__` (there it is
printed as "Exception ignored" and swallowed, so the run goes on: a SIGINT on a long GPU run
was ignored for 120 s and the run had to be killed), inside tqdm, or half-way through a commit.
And while the main thread sits in one long C call (a kernel compile, a device sync) Python
handlers do not run at all.

So a signal only *asks*: `StopSignals` replaces the SIGINT/SIGTERM handlers with one that
records the request, and the generation loop asks `requested()` between frames (on a GPU, a
poll is kept to about a second of queued frames, so the ask comes soon). A watchdog thread
learns of the signal at once through `signal.set_wakeup_fd` (the C-level handler writes to it
even while the main thread is in C code) and steps in when the loop cannot: during set-up
(building worlds, compiling kernels: nothing can be finished yet), after `grace_s` seconds
without the loop having stopped, or at a second signal. It then runs `on_force` (which commits
the finished episodes under the writer's lock and prints what was kept) and ends the process
with 128 + the signal number.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType, TracebackType

SIGNALS = (signal.SIGINT, signal.SIGTERM)
GRACE_S = 7.0  # the loop's own stop (one poll, one harvest, one commit) normally takes ~1-3 s


def exit_code(signum: int) -> int:
    """The shell's convention: 130 for SIGINT (Ctrl-C), 143 for SIGTERM."""
    return 128 + int(signum)


class StopSignals:
    """Context manager: while inside, SIGINT/SIGTERM request a stop instead of raising.

    `phase` tells the watchdog what the main thread is doing: "setup" (no episode can be
    finished: force at once), "simulating" (give the loop `grace_s`), "finishing" (the loop has
    stopped and commits: wait for it). Outside the main thread (a library call from a worker
    thread) nothing is installed and `requested()` stays False.
    """

    def __init__(self, on_force: Callable[[int], None], grace_s: float = GRACE_S) -> None:
        self.on_force = on_force
        self.grace_s = grace_s
        self.phase = "setup"
        self.signum: int | None = None
        self._count = 0
        self._since: float | None = None
        self._event = threading.Event()
        self._done = threading.Event()
        self._old: dict[int, object] = {}
        self._old_wakeup = -1
        self._pair: tuple[socket.socket, socket.socket] | None = None
        self._thread: threading.Thread | None = None

    # -- what the loop asks ------------------------------------------------------------------
    def requested(self) -> bool:
        return self._event.is_set()

    def __call__(self) -> bool:  # usable as run_episodes(stop=...)
        return self.requested()

    # -- install / remove --------------------------------------------------------------------
    def __enter__(self) -> StopSignals:
        if threading.current_thread() is not threading.main_thread():
            return self
        r, w = socket.socketpair()
        r.setblocking(False)
        w.setblocking(False)
        self._pair = (r, w)
        self._old = {s: signal.signal(s, self._handler) for s in SIGNALS}
        self._old_wakeup = signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
        self._thread = threading.Thread(target=self._watch, name="dlo-data-stop", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._done.set()
        if self._pair is None:
            return
        signal.set_wakeup_fd(self._old_wakeup)
        for s, h in self._old.items():
            signal.signal(s, h)  # type: ignore[arg-type]
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for sock in self._pair:
            sock.close()
        self._pair = None

    # -- the two halves ----------------------------------------------------------------------
    def _handler(self, signum: int, frame: FrameType | None) -> None:
        """The Python-level handler (main thread): only marks the request; the watchdog,
        woken through the wakeup fd, counts and decides."""
        self._note(signum, count=False)

    def _note(self, signum: int, *, count: bool = True) -> None:
        if self.signum is None:
            self.signum = signum
            self._since = time.monotonic()
        if count:
            self._count += 1
        self._event.set()

    def _watch(self) -> None:
        assert self._pair is not None
        r = self._pair[0]
        while not self._done.is_set():
            ready, _, _ = select.select([r], [], [], 0.2)
            if ready:
                try:
                    data = r.recv(64)
                except (BlockingIOError, OSError):
                    data = b""
                for b in data:
                    if b in SIGNALS:
                        self._note(int(b))
                        if self._count == 1:
                            self._say_stopping()
            if self._done.is_set() or self._since is None:
                continue
            late = time.monotonic() - self._since > self.grace_s
            if self.phase == "finishing":  # the loop stopped and commits: only a 2nd signal
                force = self._count >= 2
            else:
                force = self.phase == "setup" or self._count >= 2 or late
            if force:
                self._force()
                return

    def _say_stopping(self) -> None:
        if self.phase == "simulating":
            _err("\nstopping: finishing the current frame and committing every finished episode "
                 "(Ctrl-C again to stop at once, keeping the finished episodes)")

    def _force(self) -> None:
        code = exit_code(self.signum or signal.SIGINT)
        try:
            self.on_force(self.signum or signal.SIGINT)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)


def _err(line: str) -> None:
    try:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
