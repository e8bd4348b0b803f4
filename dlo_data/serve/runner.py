"""Run the service: in the foreground (the CLI) or on a background thread (tests, notebooks).

Either way it is a real uvicorn server on a real socket; the background form binds the socket
first so a free port (port 0) is known before any client starts.

Availability settings (measured in benchmarks/serve.py): no `limit_concurrency` (uvicorn
answers 503 to every request once that many *connections* are open, idle ones included), so
requests queue: on Starlette's thread pool for the work, in the kernel's accept backlog
(`BACKLOG`) for connections beyond the open-file limit, which `run` raises to its hard limit.
Idle and slow peers are closed instead: `timeout_keep_alive` after a response, the request
and stall deadlines of `protocol.py` before and during one, and h11's header size bound.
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
from dlo_data.serve.hosts import HostPolicy
from dlo_data.serve.protocol import (
    HEADER_TIMEOUT_S,
    MAX_HEADER_BYTES,
    STALL_TIMEOUT_S,
    GuardedH11Protocol,
    protocol_with,
)

BACKLOG = 2048
KEEP_ALIVE_S = 5
# the same server settings for one process and for `workers` processes
_SERVER_OPTIONS: dict[str, Any] = {"access_log": False, "lifespan": "off",
                                   "timeout_keep_alive": KEEP_ALIVE_S, "limit_concurrency": None,
                                   "backlog": BACKLOG, "h11_max_incomplete_event_size":
                                   MAX_HEADER_BYTES, "http": GuardedH11Protocol}


def _config(roots: Sequence[str | Path], token: str | None, log_level: str,
            wrap: Callable[[Any], Any] | None = None, *, hosts: HostPolicy,
            protocol: type[GuardedH11Protocol] = GuardedH11Protocol) -> uvicorn.Config:
    app = build_app(roots, token=token, hosts=hosts)
    return uvicorn.Config(wrap(app) if wrap else app, log_level=log_level,
                          **{**_SERVER_OPTIONS, "http": protocol})


ROOTS_ENV = "DLO_DATA_SERVE_ROOTS"
HOST_ENV = "DLO_DATA_SERVE_HOST"
ALLOWED_HOSTS_ENV = "DLO_DATA_SERVE_ALLOWED_HOSTS"


def app_from_env() -> Any:
    """App factory for worker processes: folders, token and hosts come through the environment."""
    from dlo_data.serve.auth import TOKEN_ENV

    roots = [r for r in os.environ.get(ROOTS_ENV, "").split(os.pathsep) if r]
    hosts = HostPolicy.for_bind(os.environ.get(HOST_ENV, "127.0.0.1"),
                                os.environ.get(ALLOWED_HOSTS_ENV, "").split(","))
    return build_app(roots, token=os.environ.get(TOKEN_ENV) or None, hosts=hosts)


def raise_open_file_limit() -> int:
    """Soft open-file limit up to the hard one (each client connection is a descriptor)."""
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        want = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 16)
        if soft != resource.RLIM_INFINITY and soft < want:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
        return int(resource.getrlimit(resource.RLIMIT_NOFILE)[0])
    except (ImportError, ValueError, OSError):
        return -1


def run(roots: Sequence[str | Path], *, host: str = "127.0.0.1", port: int = 8642,
        token: str | None = None, log_level: str = "info", workers: int = 1,
        allowed_hosts: Sequence[str] = ()) -> None:
    """Serve until interrupted; `workers` > 1 runs that many processes on one port."""
    raise_open_file_limit()
    if workers > 1:
        from dlo_data.serve.auth import TOKEN_ENV

        os.environ[ROOTS_ENV] = os.pathsep.join(str(Path(r).resolve()) for r in roots)
        os.environ[HOST_ENV] = host
        os.environ[ALLOWED_HOSTS_ENV] = ",".join(allowed_hosts)
        if token:
            os.environ[TOKEN_ENV] = token
        uvicorn.run("dlo_data.serve.runner:app_from_env", factory=True, host=host, port=port,
                    workers=workers, log_level=log_level, **_SERVER_OPTIONS)
        return
    cfg = _config(roots, token, log_level, hosts=HostPolicy.for_bind(host, allowed_hosts))
    cfg.host, cfg.port = host, port
    uvicorn.Server(cfg).run()


class BackgroundServer:
    """`with BackgroundServer([folder]) as srv: srv.url` -> 'http://127.0.0.1:PORT'."""

    def __init__(self, roots: Sequence[str | Path], *, host: str = "127.0.0.1", port: int = 0,
                 token: str | None = None, log_level: str = "warning",
                 wrap: Callable[[Any], Any] | None = None, allowed_hosts: Sequence[str] = (),
                 header_timeout_s: float = HEADER_TIMEOUT_S,
                 stall_timeout_s: float = STALL_TIMEOUT_S) -> None:
        """`wrap` puts ASGI middleware around the app (tests inject faults with it)."""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.host, self.port = self.sock.getsockname()[:2]
        self.server = uvicorn.Server(_config(
            roots, token, log_level, wrap, hosts=HostPolicy.for_bind(host, allowed_hosts),
            protocol=protocol_with(header_timeout_s, stall_timeout_s)))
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
