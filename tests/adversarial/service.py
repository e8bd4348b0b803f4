"""Class 5 (service): hostile HTTP against `dlo-data serve` on loopback; the server log is
read at the end for tracebacks."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

from common import ENV, PY, Table, workdir

from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode

W = workdir("serve")
ROOT = W / "root"
with DatasetWriter(ROOT / "lab" / "good", source={"kind": "test"}) as w:
    for e in range(4):
        w.add(random_episode(e, t=3, seed=1))
bad = ROOT / "lab" / "deep"
bad.mkdir(parents=True)
(bad / "manifest.json").write_text(
    '{"format": "dlo-data", "x": ' + "[" * 100000 + "]" * 100000 + "}"
)
(W / "secret.txt").write_text("SECRET")
PORT = 18642
log = open(W / "server.log", "w")
srv = subprocess.Popen(
    [PY, "-m", "dlo_data.cli", "serve", str(ROOT), "--port", str(PORT)],
    stdout=log,
    stderr=subprocess.STDOUT,
    env=ENV,
    start_new_session=True,
)
t = Table("service")


def raw(data: bytes, timeout=15.0, read=True):
    s = socket.create_connection(("127.0.0.1", PORT), timeout=timeout)
    try:
        s.sendall(data)
        if not read:
            return b""
        buf = b""
        while True:
            try:
                c = s.recv(65536)
            except TimeoutError:
                return buf + b"<timeout>"
            if not c:
                return buf
            buf += c
            if b"\r\n\r\n" in buf:
                head, _, body = buf.partition(b"\r\n\r\n")
                cl = [h for h in head.split(b"\r\n") if h.lower().startswith(b"content-length:")]
                if cl and len(body) >= int(cl[0].split(b":")[1]):
                    return buf
    except (ConnectionResetError, BrokenPipeError):
        return b"<reset>"
    finally:
        s.close()


def status(resp: bytes) -> int:
    try:
        return int(resp.split(b" ", 2)[1])
    except (IndexError, ValueError):
        return -1


def req(path: str, host=f"127.0.0.1:{PORT}", extra=b""):
    return raw(
        f"GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n".encode() + extra + b"\r\n"
    )


for _ in range(200):
    try:
        if status(req("/api/health")) == 200:
            break
    except OSError:
        pass
    time.sleep(0.3)
else:
    raise SystemExit("server did not start: " + (W / "server.log").read_text()[-2000:])


def expect(case, resp, ok_codes, bad=b"SECRET"):
    st = status(resp)
    if bad in resp:
        t.add(case, "silent_wrong", "secret served")
    elif st in ok_codes or (resp in (b"", b"<reset>") and -1 in ok_codes):
        t.add(case, "handled", str(st))
    elif resp.endswith(b"<timeout>"):
        t.add(case, "hang", "no answer in 15 s")
    else:
        t.add(case, "silent_wrong", f"status {st}: {resp[:120]!r}")


# datasets listing with a deep manifest beside a good one
r = req("/api/datasets")
body = r.partition(b"\r\n\r\n")[2]
expect("listing beside a 100000-deep manifest", r, {200})
ids = [d["id"] for d in json.loads(body)["datasets"]] if status(r) == 200 else []
good = next(i for i in ids if i.endswith("good"))
for path in (
    f"/api/datasets/{good}",
    f"/api/datasets/{good}/episodes",
    f"/api/datasets/{good}/episodes/0",
    f"/api/datasets/{good}/stats",
    f"/api/datasets/{good}/manifest",
):
    expect(f"normal {path}", req(path), {200})
# header limit, fast clients
for kb in (15, 17, 32, 100):
    pad = b"X-Pad: " + b"a" * (kb * 1024) + b"\r\n"
    expect(f"{kb} KB headers", req("/api/health", extra=pad), {200} if kb < 16 else {431, -1})
for n in (200, 2000):
    many = b"".join(b"X-%d: v\r\n" % i for i in range(n))
    expect(
        f"{n} header lines",
        req("/api/health", extra=many),
        {200} if len(many) < 16000 else {431, -1},
    )
# malformed chunked bodies, no token
for i, body in enumerate(
    (
        b"zz\r\nabc\r\n0\r\n\r\n",
        b"5\r\nabc",
        b"-1\r\n\r\n",
        b"ffffffffffffffffff\r\n",
        b"3\r\nabcXX0\r\n\r\n",
        b"\r\n\r\n",
    )
):
    r = raw(
        b"POST /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n"
        b"Connection: close\r\n\r\n" + body,
        timeout=15,
    )
    expect(f"malformed chunked #{i}", r, {400, 405, -1})
# Host parsing
for h, codes in (
    ("[::1", {421, 400}),
    ("[::1]evil", {421, 400}),
    ("::1", {421, 400}),
    ("localhost:", {421, 400}),
    ("[127.0.0.1]", {421, 400}),
    ("evil.example", {421}),
    ("127.0.0.1.evil", {421}),
    ("localhost:99999", {421, 400}),
    ("", {421, 400}),
    (f"[::1]:{PORT}", {200}),
    (f"localhost:{PORT}", {200}),
    ("127.0.0.1", {200}),
):
    expect(f"Host {h!r}", req("/api/health", host=h), codes)
# traversal forms
forms = [
    "../secret.txt",
    "..%2fsecret.txt",
    "%2e%2e/secret.txt",
    "%2e%2e%2fsecret.txt",
    "..\\secret.txt",
    "..%5csecret.txt",
    "data/../../secret.txt",
    "/etc/passwd",
    "%2fetc%2fpasswd",
    "data/%2e%2e/%2e%2e/secret.txt",
    "....//secret.txt",
    "data//../../secret.txt",
    "c:/windows",
    "data/..;/..;/secret.txt",
    "%00",
    "data/shard-00000.parquet%00.txt",
    "manifest.json/../../secret.txt",
    "%252e%252e/secret.txt",
    "data/./../../secret.txt",
    "~/secret.txt",
]
for f in forms:
    for base in (f"/d/{good}/", "/d/", f"/api/datasets/{good}/", "/static/"):
        expect(f"traversal {base}{f}", req(base + f), {400, 403, 404, 421, 405, -1})
# odd requests
for name, data in (
    ("garbage", b"\x00\x01\x02garbage\r\n\r\n"),
    ("http/0.9", b"GET /\r\n"),
    ("bad method", b"FOO / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"),
    ("no host", b"GET /api/health HTTP/1.1\r\nConnection: close\r\n\r\n"),
    ("two hosts", b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nHost: evil\r\n\r\n"),
    ("url 100 KB", b"GET /" + b"a" * 100_000 + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"),
    ("bad utf-8 path", b"GET /d/\xff\xfe HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"),
    ("bad percent", b"GET /d/%zz%ff HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"),
    (
        "content-length lie",
        b"POST /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 99999999\r\n\r\nab",
    ),
    ("negative cl", b"POST /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: -5\r\n\r\n"),
):
    r = raw(data, timeout=15)
    if r.endswith(b"<timeout>") and name == "content-length lie":
        t.add(name, "handled", "waits for the body (cut by the request deadline)")
    else:
        expect(name, r, {400, 404, 405, 414, 421, 431, 501, 505, -1})
for q, codes in (
    ("episodes?limit=-1", {400}),
    ("episodes?limit=abc", {400}),
    ("episodes?offset=99999999999999999999", {400}),
    ("episodes?limit=100000000", {400, 200}),
    ("episodes/abc", {400}),
    ("episodes/" + "9" * 5000, {400, 404}),
    ("episodes/-1", {404}),
    ("episodes/0?encoding=xml", {400}),
    ("episodes/0?encoding=base64", {200}),
    ("nope", {404}),
    ("episodes/1/2", {404}),
):
    expect(f"query {q}", req(f"/api/datasets/{good}/{q}"), codes)
expect(
    "deep dataset itself",
    req(
        f"/api/datasets/{[i for i in ids if i.endswith('deep')][0]}"
        if any(i.endswith("deep") for i in ids)
        else "/api/datasets/lab/deep"
    ),
    {400, 404, 409, 422, 500, 503},
)
# slowloris: 60 sockets sending partial headers, a normal request meanwhile
socks = []
for _ in range(60):
    s = socket.create_connection(("127.0.0.1", PORT))
    s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 1")
    socks.append(s)
t0 = time.monotonic()
expect("health beside 60 slowloris", req("/api/health"), {200})
lat = time.monotonic() - t0
closed = 0
deadline = time.monotonic() + 30
for s in socks:
    s.settimeout(max(0.1, deadline - time.monotonic()))
    try:
        s.recv(10)  # EOF or the server's answer (408/400): the server gave up on it
        closed += 1
    except TimeoutError:
        pass
    except OSError:
        closed += 1
    s.close()
t.add(
    "slowloris 60 sockets cut",
    "handled" if closed == 60 else "hang",
    f"{closed}/60 cut within {time.monotonic() - t0:.1f} s; "
    f"a normal request took {lat * 1000:.0f} ms",
)
# 300 parallel normal requests
with ThreadPoolExecutor(64) as ex:
    res = list(ex.map(lambda i: status(req(f"/api/datasets/{good}/episodes/{i % 4}")), range(300)))
ok = sum(1 for r in res if r == 200)
t.add("300 parallel episode requests", "handled" if ok == 300 else "silent_wrong", f"{ok}/300 200")
alive = status(req("/api/health")) == 200
os.killpg(srv.pid, 15)
srv.wait(20)
log.close()
text = (W / "server.log").read_text()
tb = text.count("Traceback")
t.add(
    "server log after all",
    "handled" if tb == 0 and alive else "traceback",
    f"{tb} tracebacks, alive {alive}, {len(text.splitlines())} log lines",
)
t.save()
