"""A lab serves a folder of datasets: the JSON API answers what a user asks, arrays arrive
exact, every route wants the token, nothing outside the folder is reachable, writes are refused
and many clients at once get correct answers."""

from __future__ import annotations

import base64
import http.client
import json
import os
import random
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from _serve_helpers import served_folder, write_dataset

from dlo_data import open_dataset
from dlo_data.serve import BackgroundServer

TOKEN = "lab-token-123"
SECRET = "TOP-SECRET-MARKER"


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("site")
    lab = served_folder(tmp)
    (tmp / "secret.txt").write_text(SECRET)
    outside = write_dataset(tmp / "outside_ds", n=2, t=4)
    (lab / "evil_link").symlink_to(outside, target_is_directory=True)  # dir symlink out
    # a dataset whose shard is a symlink to a file outside the served folder
    sneaky = write_dataset(lab / "sneaky", n=2, t=4)
    shard = sneaky / "data" / "shard-00000.parquet"
    (tmp / "stolen.parquet").write_bytes(shard.read_bytes())
    shard.unlink()
    shard.symlink_to(tmp / "stolen.parquet")
    # a forged manifest naming a file outside the folder as its shard
    forged = write_dataset(lab / "forged", n=2, t=4)
    doc = json.loads((forged / "manifest.json").read_text())
    doc["shards"][0]["parquet"]["path"] = "../../secret.txt"
    (forged / "manifest.json").write_text(json.dumps(doc))
    with BackgroundServer([lab], token=TOKEN) as srv:
        yield srv, lab, tmp


def raw_get(srv, path: str, headers: dict[str, str] | None = None, method: str = "GET"):
    """One request with the path sent byte for byte (no client-side normalisation)."""
    c = http.client.HTTPConnection(srv.host, srv.port, timeout=20)
    try:
        c.putrequest(method, path, skip_accept_encoding=True)
        if headers is None:
            headers = {"Authorization": f"Bearer {TOKEN}"}
        for k, v in headers.items():
            c.putheader(k, v)
        c.endheaders()
        r = c.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        c.close()


def get_json(srv, path: str):
    status, _, body = raw_get(srv, path)
    assert status == 200, (path, status, body[:200])
    return json.loads(body)


def decode(a: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(a["data"]), dtype=np.dtype(a["dtype"]).newbyteorder(
        "<")).reshape(a["shape"])


def test_datasets_listed_with_ids_and_totals(site):
    srv, lab, _ = site
    ds = {d["id"]: d for d in get_json(srv, "/api/datasets")["datasets"]}
    assert {"lab/quick", "lab/real/part1", "lab/sneaky"} <= set(ds)
    assert not any("evil" in k for k in ds)  # symlinked folder is not followed
    q = ds["lab/quick"]
    assert q["episodes"] == 12 and q["transitions"] == 240 and q["shards"] >= 2
    assert q["sources"] == {"real": 6, "sim": 6} and q["url"] == "/d/lab/quick"
    assert get_json(srv, "/api/datasets/lab/quick")["episodes"] == 12


def test_episode_filters_and_paging(site):
    srv, _, _ = site
    r = get_json(srv, "/api/datasets/lab/quick/episodes?source=sim&rope=blue")
    assert [e["id"] for e in r["episodes"]] == [1, 5, 7, 11]
    assert all(e["source"] == "sim" and e["rope_id"] == "blue" for e in r["episodes"])
    assert r["facets"]["rope"] == {"white": 4, "blue": 8}
    page = get_json(srv, "/api/datasets/lab/quick/episodes?offset=10&limit=5")
    assert page["total"] == 12 and [e["id"] for e in page["episodes"]] == [10, 11]
    assert raw_get(srv, "/api/datasets/lab/quick/episodes?limit=abc")[0] == 400


def test_episode_arrays_equal_local(site):
    srv, lab, _ = site
    local = open_dataset(lab / "quick")
    for eid in (0, 7, 11):
        ep = local.episode(eid)
        j = get_json(srv, f"/api/datasets/lab/quick/episodes/{eid}")
        np.testing.assert_array_equal(np.asarray(j["states"], dtype=np.float32), ep.states)
        np.testing.assert_array_equal(np.asarray(j["active"]), ep.active)
        np.testing.assert_array_equal(np.asarray(j["index"]), ep.index)
        np.testing.assert_array_equal(np.asarray(j["delta"], dtype=np.float32), ep.delta)
        b = get_json(srv, f"/api/datasets/lab/quick/episodes/{eid}?encoding=base64")
        np.testing.assert_array_equal(decode(b["states"]), ep.states)
        np.testing.assert_array_equal(decode(b["delta"]), ep.delta)
        np.testing.assert_array_equal(decode(b["active"]).astype(bool), ep.active)
        np.testing.assert_array_equal(decode(b["timestamps"]), ep.timestamps)
        assert b["source"] == ep.source and b["rope_id"] == ep.rope_id
    assert raw_get(srv, "/api/datasets/lab/quick/episodes/999")[0] == 404
    assert raw_get(srv, "/api/datasets/lab/quick/episodes/x")[0] == 400


def test_stats_manifest_and_openapi(site):
    srv, lab, _ = site
    s = get_json(srv, "/api/datasets/lab/quick/stats")
    assert sum(s["action_split"].values()) == 240
    h = s["delta_magnitude_mm"]
    assert len(h["edges"]) == len(h["counts"]) + 1 and sum(h["counts"]) > 240
    assert 5.0 - 1 <= h["edges"][0] and h["edges"][-1] <= 30.0 + 1  # |delta| in [5, 30] mm
    assert len(s["grasp_index_hist"]) == 70
    m = get_json(srv, "/api/datasets/lab/quick/manifest")
    assert m == json.loads((lab / "quick" / "manifest.json").read_text())
    doc = get_json(srv, "/openapi.json")
    assert doc["openapi"].startswith("3.") and "/api/datasets/{dataset}/episodes" in doc["paths"]


def test_shard_files_with_range_requests(site):
    srv, lab, _ = site
    shard = (lab / "quick" / "data" / "shard-00000.parquet").read_bytes()
    status, headers, body = raw_get(srv, "/d/lab/quick/data/shard-00000.parquet")
    assert status == 200 and body == shard
    auth = {"Authorization": f"Bearer {TOKEN}"}
    status, headers, body = raw_get(srv, "/d/lab/quick/data/shard-00000.parquet",
                                    {**auth, "Range": "bytes=100-1099"})
    assert status == 206 and body == shard[100:1100]
    assert headers["content-range"] == f"bytes 100-1099/{len(shard)}"
    status, headers, body = raw_get(srv, "/d/lab/quick/data/shard-00000.parquet",
                                    {**auth, "Range": f"bytes=-{16}"})
    assert status == 206 and body == shard[-16:]
    status, headers, _ = raw_get(srv, "/d/lab/quick/data/shard-00000.parquet", method="HEAD")
    assert status == 200 and int(headers["content-length"]) == len(shard)
    assert raw_get(srv, "/d/lab/quick/mcap/shard-00000.mcap")[0] == 200


ROUTES = ["/", "/static/viewer.js", "/api/health", "/api/datasets", "/openapi.json",
          "/api/datasets/lab/quick/episodes/0", "/d/lab/quick/manifest.json",
          "/d/lab/quick/data/shard-00000.parquet", "/nope"]


@pytest.mark.parametrize("route", ROUTES)
def test_every_route_wants_the_token(site, route):
    srv, _, _ = site
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"},
                    {"Cookie": "dlo_data_token=wrong"}):
        status, h, body = raw_get(srv, route, headers)
        assert status == 401, (route, headers, status)
        assert b"PAR1" not in body and b"episodes" not in body
    sep = "&" if "?" in route else "?"
    status, h, _ = raw_get(srv, f"{route}{sep}token={TOKEN}", {})
    assert status in (200, 404)
    assert "dlo_data_token" in h.get("set-cookie", "")
    assert raw_get(srv, route, {"Cookie": f"dlo_data_token={TOKEN}"})[0] in (200, 404)


TRAVERSALS = [
    "/d/lab/quick/../../secret.txt",
    "/d/lab/quick/../../../../../../etc/passwd",
    "/d/lab/quick/%2e%2e/%2e%2e/secret.txt",
    "/d/lab/quick/data/..%2f..%2f..%2fsecret.txt",
    "/d/lab/quick/data/%2e%2e%2f%2e%2e%2f%2e%2e%2fsecret.txt",
    "/d/lab/quick/data/%252e%252e%252f%252e%252e%252fsecret.txt",
    "/d/lab/quick/..%5c..%5csecret.txt",
    "/d/%2e%2e/secret.txt",
    "/d/..%2fsecret.txt",
    "/d//etc/passwd",
    "/d/lab/quick//etc/passwd",
    "/d/lab/quick/%2fetc%2fpasswd",
    "/d/lab/evil_link/manifest.json",
    "/d/lab/evil_link/data/shard-00000.parquet",
    "/d/lab/sneaky/data/shard-00000.parquet",
    "/d/lab/forged/../../secret.txt",
    "/d/lab/forged/..%2f..%2fsecret.txt",
    "/d/lab/quick/data/",
    "/d/lab/quick/meta/../manifest.json/../../secret.txt",
    "/api/datasets/../../secret.txt",
    "/api/datasets/%2e%2e/%2e%2e/secret.txt/manifest",
    "/api/datasets/lab/evil_link/manifest",
    "/static/../app.py",
    "/static/..%2fapp.py",
    "/static/%2e%2e%2fcatalog.py",
]


@pytest.mark.parametrize("path", TRAVERSALS)
def test_traversal_and_symlinks_refused(site, path):
    srv, _, _ = site
    status, _, body = raw_get(srv, path)
    assert status in (400, 403, 404), (path, status)
    assert SECRET.encode() not in body and b"PAR1" not in body and b"import" not in body


def test_read_only(site):
    srv, lab, _ = site
    before = sorted(p.name for p in (lab / "quick").rglob("*"))
    for method in ("POST", "PUT", "DELETE", "PATCH"):
        status, h, _ = raw_get(srv, "/d/lab/quick/manifest.json", method=method)
        assert status == 405 and "GET" in h.get("allow", "")
    assert sorted(p.name for p in (lab / "quick").rglob("*")) == before


def test_concurrent_clients_get_correct_episodes(site):
    srv, lab, _ = site
    local = open_dataset(lab / "quick")
    expect = {e: np.asarray(local.episode(e).states) for e in range(12)}
    shard = (lab / "quick" / "data" / "shard-00001.parquet").read_bytes()

    def client(seed: int) -> int:
        rng = random.Random(seed)
        ok = 0
        for _ in range(6):
            if rng.random() < 0.3:
                a = rng.randrange(0, len(shard) - 200)
                status, _, body = raw_get(srv, "/d/lab/quick/data/shard-00001.parquet",
                                          {"Authorization": f"Bearer {TOKEN}",
                                           "Range": f"bytes={a}-{a + 199}"})
                assert status == 206 and body == shard[a:a + 200]
            else:
                e = rng.randrange(12)
                b = get_json(srv, f"/api/datasets/lab/quick/episodes/{e}?encoding=base64")
                np.testing.assert_array_equal(decode(b["states"]), expect[e])
            ok += 1
        return ok

    with ThreadPoolExecutor(32) as pool:
        assert sum(pool.map(client, range(32))) == 32 * 6


def test_dataset_reopened_after_it_grows(site, tmp_path):
    srv, lab, _ = site
    from dlo_data import DatasetWriter
    from dlo_data.synthetic import random_episode

    assert get_json(srv, "/api/datasets/lab/real/part1/episodes")["total"] == 5
    get_json(srv, "/api/datasets/lab/real/part1/episodes/4")
    with DatasetWriter(lab / "real" / "part1", resume=True) as w:
        w.add(random_episode(5, t=8, seed=3, source="real", rope_id="blue"))
    os.utime(lab / "real" / "part1" / "manifest.json")
    assert get_json(srv, "/api/datasets/lab/real/part1/episodes")["total"] == 6
    assert get_json(srv, "/api/datasets/lab/real/part1/episodes/5")["transitions"] == 8


def test_server_reader_keeps_few_row_groups_decoded(tmp_path):
    from dlo_data import DatasetWriter
    from dlo_data.synthetic import random_episode

    root = tmp_path / "rg"
    with DatasetWriter(root, source={"kind": "test"}, row_group_bytes=20_000,
                       target_shard_bytes=150_000) as w:
        for e in range(30):
            w.add(random_episode(e, t=12, seed=9))
    local, bounded = open_dataset(root), open_dataset(root, fetch="row_group", max_groups=2)
    for e in [*range(30), *range(29, -1, -3)]:
        np.testing.assert_array_equal(bounded.episode(e).states, local.episode(e).states)
        assert len(bounded.source.groups) <= 2
    assert not bounded.source.shards  # whole shards were never decoded
