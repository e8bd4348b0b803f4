"""Hostile and broken input to `dlo-data serve` (issue 18, "The service"): files outside a dataset,
DNS rebinding, odd tokens, NaN and stray files, idle and slow connections, many clients."""

from __future__ import annotations

import hashlib
import http.client
import json
import logging
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from _serve_helpers import write_dataset

from dlo_data.errors import DloDataError
from dlo_data.serve import BackgroundServer, build_app
from dlo_data.serve.auth import check_token
from dlo_data.serve.hosts import HostPolicy

SECRET = "TOP-SECRET-MARKER"


def request(srv: BackgroundServer, path: str, host: str | None = None,
            headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    c = http.client.HTTPConnection(srv.host, srv.port, timeout=20)
    try:
        c.putrequest("GET", path, skip_host=host is not None, skip_accept_encoding=True)
        if host is not None:
            c.putheader("Host", host)
        for k, v in (headers or {}).items():
            c.putheader(k, v)
        c.endheaders()
        r = c.getresponse()
        return r.status, r.read()
    finally:
        c.close()


def _rehash(ds: Path) -> None:
    """Make the manifest agree with rewritten shards (sizes and sha256), as a forger would."""
    doc = json.loads((ds / "manifest.json").read_text())
    for s in doc["shards"]:
        for key in ("parquet", "mcap"):
            e = s.get(key)
            if e:
                data = (ds / e["path"]).read_bytes()
                e["bytes"], e["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    (ds / "manifest.json").write_text(json.dumps(doc))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hard")
    lab = tmp / "lab"
    write_dataset(lab / "good", n=4, t=6)
    (lab / "secret.txt").write_text(SECRET)  # inside the served root, outside every dataset
    # 1. a manifest naming ../secret.txt
    forged = write_dataset(lab / "forged", n=2, t=4)
    doc = json.loads((forged / "manifest.json").read_text())
    doc["shards"][0]["mcap"]["path"] = "../secret.txt"
    (forged / "manifest.json").write_text(json.dumps(doc))
    # 2. a shard that is a symlink to a file inside the served root but outside the dataset
    linked = write_dataset(lab / "linked", n=2, t=4)
    other = write_dataset(lab / "other", n=2, t=4)
    mcap = linked / "mcap" / "shard-00000.mcap"
    mcap.unlink()
    mcap.symlink_to(lab / "secret.txt")
    shard = linked / "data" / "shard-00000.parquet"
    shard.unlink()
    shard.symlink_to(other / "data" / "shard-00000.parquet")
    # 3. a stray file beside the shards
    stray = write_dataset(lab / "stray", n=3, t=5)
    (stray / "notes.txt").write_text("mine")
    (stray / "data" / "old-copy.parquet").write_bytes(b"PAR1")
    # 4. NaN in one state of episode 1
    nan = write_dataset(lab / "nan", n=3, t=5)
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = nan / "data" / "shard-00000.parquet"
    t = pq.read_table(p)
    rows = np.asarray(t.column("episode_id").to_numpy())
    at = int(np.flatnonzero(rows == 1)[2])  # episode 1, step 2
    states = t.column("state").combine_chunks()
    flat = states.values.to_numpy(zero_copy_only=False).copy()
    flat[at * 210 + 5] = np.nan
    new = pa.FixedSizeListArray.from_arrays(pa.array(flat, type=pa.float32()), 210)
    t = t.set_column(t.schema.get_field_index("state"), t.schema.field("state"), new)
    # written by the store's own shard writer, so its row-group checksums hold: the NaN is
    # data a producer wrote, not corruption (that is refused earlier, tests/test_store_checksums)
    from dlo_data.store.parquet_shard import write_parquet_shard

    groups = pq.ParquetFile(p).metadata
    bounds, at_row = [], 0
    for g in range(groups.num_row_groups):
        bounds.append(at_row)
        at_row += groups.row_group(g).num_rows
    footer = write_parquet_shard(t, p, bounds, {})
    _rehash(nan)
    doc = json.loads((nan / "manifest.json").read_text())
    doc["shards"][0]["footer_crc32"] = footer
    (nan / "manifest.json").write_text(json.dumps(doc))
    with BackgroundServer([lab], header_timeout_s=1.0, stall_timeout_s=2.0) as srv:
        yield srv, lab


@pytest.mark.parametrize("path", ["/d/lab/forged/mcap/shard-00000.mcap",
                                  "/d/lab/forged/../secret.txt",
                                  "/api/datasets/lab/forged/episodes/0",
                                  "/d/lab/forged/manifest.json",
                                  "/d/lab/linked/data/shard-00000.parquet",
                                  "/d/lab/linked/mcap/shard-00000.mcap",
                                  "/api/datasets/lab/linked/episodes/0",
                                  "/d/lab/secret.txt"])
def test_files_outside_the_dataset_are_never_served(site, path):
    srv, _ = site
    status, body = request(srv, path)
    assert status in (403, 404), (path, status, body[:200])
    assert SECRET.encode() not in body and b"PAR1" not in body
    msg = json.loads(body)["error"]
    if status == 403:
        assert "unsafe shard path '../secret.txt'" in msg or "leads out of the dataset" in msg


def test_forged_dataset_listed_with_its_reason(site):
    srv, _ = site
    status, body = request(srv, "/api/datasets")
    by_id = {d["id"]: d for d in json.loads(body)["datasets"]}
    assert "unsafe shard path '../secret.txt'" in by_id["lab/forged"]["error"]
    assert by_id["lab/good"]["episodes"] == 4


def test_a_stray_file_warns_by_name_and_episodes_still_load(site):
    srv, lab = site
    for e in range(3):
        status, body = request(srv, f"/api/datasets/lab/stray/episodes/{e}")
        assert status == 200, body[:300]
    summary = json.loads(request(srv, "/api/datasets/lab/stray")[1])
    assert any("notes.txt" in w for w in summary["warnings"])
    assert any("data/old-copy.parquet" in w for w in summary["warnings"])
    assert "warnings" not in json.loads(request(srv, "/api/datasets/lab/good")[1])


def test_nan_in_an_episode_is_a_clear_json_error_without_traceback(site, caplog):
    srv, _ = site
    with caplog.at_level(logging.DEBUG):
        status, body = request(srv, "/api/datasets/lab/nan/episodes/1")
        ok, _ = request(srv, "/api/datasets/lab/nan/episodes/0")
    assert 400 <= status < 600 and status != 500, (status, body[:300])
    err = json.loads(body)["error"]
    assert "episode 1" in err and "NaN" in err and "step 2" in err and "lab/nan" in err
    assert ok == 200  # the undamaged episodes of the shard still load
    assert "Traceback" not in caplog.text
    assert not any(r.exc_info for r in caplog.records)


@pytest.mark.parametrize("host,status", [("evil.example", 421), ("evil.example:8642", 421),
                                         ("localhost", 200), ("LOCALHOST.:1", 200),
                                         ("127.0.0.1", 200), ("127.5.6.7:80", 200),
                                         ("[::1]:8642", 200), ("10.0.0.1", 421),
                                         ("lab.example", 421)])
def test_host_header_must_name_the_bound_address(site, host, status):
    srv, _ = site
    code, body = request(srv, "/api/datasets", host=host)
    assert code == status, (host, code)
    if status == 421:
        assert b"datasets" not in body[:30] and b"--allowed-hosts" in body


def test_allowed_hosts_and_wildcard_binds():
    lab = HostPolicy.for_bind("127.0.0.1", ["lab.example", "192.168.1.9"])
    assert lab.allows("lab.example:8642") and lab.allows("192.168.1.9")
    assert not lab.allows("evil.example") and not lab.allows("192.168.1.10")
    wide = HostPolicy.for_bind("0.0.0.0")
    assert wide.allows("192.168.1.10:8642") and wide.allows(socket.gethostname())
    assert not wide.allows("evil.example")
    fixed = HostPolicy.for_bind("192.168.1.9")
    assert fixed.allows("192.168.1.9") and not fixed.allows("192.168.1.10")
    assert HostPolicy.for_bind("127.0.0.1", ["*"]).allows("anything.example")


@pytest.mark.parametrize("token", ["tökén", "with space", 'quo"te', "semi;colon", "a,b",
                                   "back\\slash", "tab\there", "\u2028"])
def test_tokens_that_cannot_travel_are_refused_at_start(token, tmp_path):
    with pytest.raises(DloDataError, match="access token has") as exc:
        build_app([tmp_path], token=token)
    assert token not in str(exc.value)  # the secret itself is never echoed
    assert check_token("Ab0-_.~+/=!") == "Ab0-_.~+/=!"


def test_token_with_plus_works_in_header_cookie_and_query(tmp_path):
    write_dataset(tmp_path / "lab" / "ds", n=1, t=3)
    tok = "a+b/c=="
    with BackgroundServer([tmp_path / "lab"], token=tok) as srv:
        assert request(srv, "/api/datasets", headers={"Authorization": f"Bearer {tok}"})[0] == 200
        assert request(srv, f"/api/datasets?token={tok}")[0] == 200
        assert request(srv, "/api/datasets", headers={"Cookie": f"dlo_data_token={tok}"})[0] \
            == 200
        assert request(srv, "/api/datasets", headers={"Authorization": "Bearer a b/c=="})[0] \
            == 401


def _closed_by_server(s: socket.socket, within_s: float) -> bool:
    s.settimeout(within_s)
    try:
        return s.recv(1) == b""
    except TimeoutError:
        return False
    except OSError:
        return True


def test_300_idle_connections_neither_block_nor_linger(site):
    srv, _ = site
    idle = [socket.create_connection((srv.host, srv.port)) for _ in range(300)]
    try:
        slow = socket.create_connection((srv.host, srv.port))
        slow.sendall(b"GET /api/datasets HTTP/1.1\r\n")  # headers that never finish
        t0 = time.monotonic()
        status, _ = request(srv, "/api/datasets/lab/good/episodes/1")
        assert status == 200 and time.monotonic() - t0 < 5
        for _ in range(3):  # a trickle of header bytes does not reset the deadline
            time.sleep(0.3)
            try:
                slow.sendall(b"X")
            except OSError:
                break
        assert _closed_by_server(slow, 3.0)
        assert all(_closed_by_server(s, 3.0) for s in idle[:20])
    finally:
        for s in idle:
            s.close()


def test_many_simultaneous_requests_are_queued_not_refused(site):
    srv, _ = site
    n = 400
    socks = [socket.create_connection((srv.host, srv.port)) for _ in range(n)]
    try:
        for s in socks:
            s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        codes = []
        for s in socks:
            s.settimeout(30)
            data = b""
            while chunk := s.recv(65536):
                data += chunk
            codes.append(int(data.split(b" ", 2)[1]))
    finally:
        for s in socks:
            s.close()
    assert codes == [200] * n


def test_a_reader_that_stops_reading_is_cut_off(site):
    srv, lab = site
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((srv.host, srv.port))
    n = 400
    try:
        path = "/d/lab/good/data/shard-00000.parquet"
        size = (lab / "good" / "data" / "shard-00000.parquet").stat().st_size
        # pipelined: n * size bytes, far more than the socket buffers hold
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode() * n)
        time.sleep(4)  # never read; the stall deadline is 2 s
        got = 0
        s.settimeout(5)
        try:
            while chunk := s.recv(1 << 20):
                got += len(chunk)
        except OSError:
            pass
        assert got < n * size  # the server gave up instead of waiting for ever
    finally:
        s.close()
    assert request(srv, "/api/health")[0] == 200


def test_byte_flips_in_a_served_shard_are_never_served_as_data(tmp_path, caplog):
    """Random single-byte flips in a served Parquet shard: every episode request answers either
    exactly the clean episode or a JSON error (no silent wrong states, no traceback)."""
    ds = write_dataset(tmp_path / "lab" / "flip", n=4, t=6, shard_bytes=10**9)
    shard = ds / "data" / "shard-00000.parquet"
    original = shard.read_bytes()
    with BackgroundServer([tmp_path / "lab"]) as srv:
        clean = {e: json.loads(request(srv, f"/api/datasets/lab/flip/episodes/{e}?encoding="
                                            "base64")[1])["states"] for e in range(4)}
    outcomes = []
    rng = np.random.default_rng(18)
    with caplog.at_level(logging.DEBUG):
        for _ in range(12):
            at = int(rng.integers(4, len(original) - 8))  # past the magic, before the tail
            data = bytearray(original)
            data[at] ^= int(rng.integers(1, 256))
            shard.write_bytes(bytes(data))
            with BackgroundServer([tmp_path / "lab"]) as srv:  # a fresh server: no warm cache
                for e in range(4):
                    status, body = request(srv, f"/api/datasets/lab/flip/episodes/{e}"
                                                "?encoding=base64")
                    if status == 200:
                        got = json.loads(body)["states"]
                        assert got == clean[e], f"flip at byte {at}: episode {e} served wrong"
                        outcomes.append("clean")
                    else:
                        assert 400 <= status < 600 and "error" in json.loads(body), body[:200]
                        outcomes.append("refused")
    shard.write_bytes(original)
    assert "refused" in outcomes  # the flips were seen, not just lucky
    assert "Traceback" not in caplog.text
