"""Run the service: in the foreground (the CLI) or on a background thread (tests, notebooks).

Either way it is a real uvicorn server on a real socket; the background form binds the socket
first so a free port (port 0) is known before any client starts.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import uvicorn

from dlo_data.serve.app import build_app

# the same server settings for one process and for `workers` processes
_SERVER_OPTIONS: dict[str, Any] = {"access_log": False, "lifespan": "off",
                                   "timeout_keep_alive": 30, "limit_concurrency": 256}


def _config(roots: Sequence[str | Path], token: str | None, log_level: str,
            wrap: Callable[[Any], Any] | None = None) -> uvicorn.Config:
    app = build_app(roots, token=token)
    return uvicorn.Config(wrap(app) if wrap else app, log_level=log_level, **_SERVER_OPTIONS)


ROOTS_ENV = "DLO_DATA_SERVE_ROOTS"


def app_from_env() -> Any:
    """App factory for worker processes: folders and token come through the environment."""
    from dlo_data.serve.auth import TOKEN_ENV

    roots = [r for r in os.environ.get(ROOTS_ENV, "").split(os.pathsep) if r]
    return build_app(roots, token=os.environ.get(TOKEN_ENV) or None)


def run(roots: Sequence[str | Path], *, host: str = "127.0.0.1", port: int = 8642,
        token: str | None = None, log_level: str = "info", workers: int = 1) -> None:
    """Serve until interrupted; `workers` > 1 runs that many processes on one port."""
    if workers > 1:
        from dlo_data.serve.auth import TOKEN_ENV

        os.environ[ROOTS_ENV] = os.pathsep.join(str(Path(r).resolve()) for r in roots)
        if token:
            os.environ[TOKEN_ENV] = token
        uvicorn.run("dlo_data.serve.runner:app_from_env", factory=True, host=host, port=port,
                    workers=workers, log_level=log_level, **_SERVER_OPTIONS)
        return
    cfg = _config(roots, token, log_level)
    cfg.host, cfg.port = host, port
    uvicorn.Server(cfg).run()


class BackgroundServer:
    """`with BackgroundServer([folder]) as srv: srv.url` -> 'http://127.0.0.1:PORT'."""

    def __init__(self, roots: Sequence[str | Path], *, host: str = "127.0.0.1", port: int = 0,
                 token: str | None = None, log_level: str = "warning",
                 wrap: Callable[[Any], Any] | None = None) -> None:
        """`wrap` puts ASGI middleware around the app (tests inject faults with it)."""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.host, self.port = self.sock.getsockname()[:2]
        self.server = uvicorn.Server(_config(roots, token, log_level, wrap))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       daemon=True, name="dlo-data-serve")

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> BackgroundServer:
        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("dlo-data server did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.sock.close()

    def __enter__(self) -> BackgroundServer:
        return self.start()

    def __exit__(self, t: type[BaseException] | None, e: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
