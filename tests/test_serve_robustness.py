"""The service against hostile requests and folders (issue 33, item 5): the header limit for
every client, a malformed request answered 400 without a traceback in the log, a bad manifest
under the served folder skipped with one warning (not 500 for every dataset), strict Host
parsing."""

from __future__ import annotations

import json
import logging
import socket
import urllib.request
from pathlib import Path

import pytest
from _serve_helpers import write_dataset

from dlo_data.serve import BackgroundServer
from dlo_data.serve.hosts import HostPolicy, parse_host_header

TOKEN = "robust-token"


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    lab = tmp_path_factory.mktemp("robust") / "lab"
    write_dataset(lab / "good", n=2, t=4)
    (lab / "deep").mkdir()
    (lab / "deep" / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    return lab


def _raw(srv: BackgroundServer, data: bytes) -> bytes:
    """Send `data` in one write (a fast client); the whole answer until the server closes or
    2 s pass."""
    with socket.create_connection((srv.host, srv.port), timeout=5) as s:
        s.sendall(data)
        s.settimeout(2.0)
        out = b""
        try:
            while chunk := s.recv(65536):
                out += chunk
        except (TimeoutError, ConnectionResetError):
            pass
    return out


def _get(path: str, host: bytes = b"127.0.0.1", extra: bytes = b"") -> bytes:
    return (b"GET " + path.encode() + b" HTTP/1.1\r\nHost: " + host + b"\r\nAuthorization: "
            b"Bearer " + TOKEN.encode() + b"\r\n" + extra + b"Connection: close\r\n\r\n")


def test_the_header_limit_holds_for_a_fast_client(lab: Path) -> None:
    with BackgroundServer([lab], token=TOKEN) as srv:
        for size, status in ((15_000, b"200"), (17_000, b"431"), (100_000, b"431")):
            answer = _raw(srv, _get("/api/health", extra=b"X-Big: " + b"a" * size + b"\r\n"))
            assert answer.startswith(b"HTTP/1.1 " + status), (size, answer[:80])


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_a_malformed_chunked_request_is_400_without_a_traceback(lab: Path) -> None:
    """It logged uvicorn's 400 line and then 'Exception in ASGI application' with a 40-line
    traceback, each time (log flooding)."""
    bad = (b"POST /api/datasets HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n"
           b"\r\nzz\r\nxx\r\n0\r\n\r\n")
    seen = _Records()
    srv = BackgroundServer([lab], token=TOKEN)  # uvicorn configures its loggers here
    uvicorn_log = logging.getLogger("uvicorn")  # which do not propagate to the root logger
    uvicorn_log.addHandler(seen)
    try:
        with srv:
            for _ in range(3):
                assert _raw(srv, bad).startswith(b"HTTP/1.1 400")
            assert _raw(srv, _get("/api/health")).startswith(b"HTTP/1.1 200")
    finally:
        uvicorn_log.removeHandler(seen)
    logged = seen.records
    assert logged, "uvicorn's own line about the bad request was not seen"
    assert all(r.exc_info is None for r in logged), [r.getMessage() for r in logged]
    assert not any("Traceback" in r.getMessage() or "Exception in ASGI" in r.getMessage()
                   for r in logged)
    assert len(logged) <= 3  # at most uvicorn's one line per bad request


def test_a_bad_manifest_under_the_served_folder_is_skipped_with_one_warning(
        lab: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING), BackgroundServer([lab], token=TOKEN) as srv:
        for _ in range(2):
            req = urllib.request.Request(f"{srv.url}/api/datasets",
                                         headers={"Authorization": f"Bearer {TOKEN}"})
            with urllib.request.urlopen(req, timeout=10) as r:
                assert r.status == 200
                listing = {d["id"]: d for d in json.load(r)["datasets"]}
    assert listing["lab/good"]["episodes"] == 2
    assert "nested too deeply" in listing["lab/deep"]["error"]
    warned = [r for r in caplog.records if "lab/deep" in r.getMessage()]
    assert len(warned) == 1, [r.getMessage() for r in warned]
    assert str(lab) not in warned[0].getMessage()  # the server's paths stay its own


@pytest.mark.parametrize("host,status", [(b"[::1", b"421"), (b"[::1]evil", b"421"),
                                         (b"::1", b"421"), (b"[::1]:8642", b"200"),
                                         (b"localhost:", b"421"), (b"127.0.0.1:8642", b"200"),
                                         (b"[127.0.0.1]", b"421"), (b"localhost:99999", b"421")])
def test_host_headers_are_parsed_strictly(lab: Path, host: bytes, status: bytes) -> None:
    with BackgroundServer([lab], token=TOKEN) as srv:
        answer = _raw(srv, _get("/api/health", host=host))
    assert answer.startswith(b"HTTP/1.1 " + status), (host, answer[:80])


def test_strict_host_parse_and_policy() -> None:
    assert parse_host_header("[::1]evil") is None and parse_host_header("[::1") is None
    assert parse_host_header("[::1]:80") == "::1"
    assert parse_host_header("Lab.Example.:8642") == "lab.example"
    assert parse_host_header("localhost:65535") == "localhost"
    for port in ("65536", "99999", "123456"):  # no port at all: refused, not a loopback name
        assert parse_host_header(f"localhost:{port}") is None
        assert parse_host_header(f"[::1]:{port}") is None
    loop = HostPolicy.for_bind("127.0.0.1")
    assert not loop.allows("[::1]evil") and loop.allows("[::1]")
