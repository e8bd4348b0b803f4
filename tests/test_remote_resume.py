"""Remote downloads across restarts and missing files: a partial download survives the process
and is resumed (then verified against the manifest's sha256), and a 404 says "not found: URL"
at once instead of "download failed after 4 attempts"."""

from __future__ import annotations

import json
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from _serve_helpers import write_dataset

from dlo_data import open_dataset
from dlo_data.remote import RemoteNotFoundError, RetryPolicy, resolve_dataset_path
from dlo_data.remote.mirror import PARTIAL_DIR
from dlo_data.serve import BackgroundServer

CHUNK = 16 << 10
FAST = RetryPolicy(attempts=2, backoff_s=0.01, chunk_bytes=CHUNK)
SHARD = "shard-00000.parquet"


class CutAfter:
    """ASGI middleware: the first `ok` range requests of SHARD pass, later ones get a 503
    while `.broken` is set (the network going down mid-download); counts every request."""

    def __init__(self, app, ok: int) -> None:
        self.app, self.ok, self.broken = app, ok, True
        self.ranges: list[str] = []
        self.paths: Counter[str] = Counter()
        self._lock = threading.Lock()

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            name = scope["path"].rsplit("/", 1)[-1]
            with self._lock:
                self.paths[name] += 1
                if name == SHARD:
                    rng = dict(scope["headers"]).get(b"range", b"").decode()
                    self.ranges.append(rng)
                    cut = self.broken and len(self.ranges) > self.ok
            if name == SHARD and cut:
                await send({"type": "http.response.start", "status": 503, "headers": []})
                await send({"type": "http.response.body", "body": b"down"})
                return None
        return await self.app(scope, receive, send)


@pytest.fixture()
def lab(tmp_path: Path) -> Path:
    write_dataset(tmp_path / "lab" / "ds", n=6, t=20, shard_bytes=10**7)  # one shard
    return tmp_path / "lab"


def _serve(lab: Path, ok: int):
    holder: dict[str, CutAfter] = {}

    def wrap(app):
        holder["m"] = CutAfter(app, ok)
        return holder["m"]

    srv = BackgroundServer([lab], wrap=wrap, log_level="critical")
    return srv, holder["m"]


def _range_start(r: str) -> int:
    return int(r.split("=")[1].split("-")[0])


def test_a_partial_download_is_resumed_by_the_next_process(lab: Path, tmp_path: Path) -> None:
    size = (lab / "ds" / "data" / SHARD).stat().st_size
    assert size > 4 * CHUNK
    srv, cut = _serve(lab, ok=3)
    with srv:
        url = f"{srv.url}/d/lab/ds"
        with pytest.raises(Exception, match="download failed"):
            resolve_dataset_path(url, tmp_path / "cache", policy=FAST, workers=1)
        partials = list((tmp_path / "cache").rglob("*.part"))
        assert len(partials) == 1 and partials[0].stat().st_size == 3 * CHUNK
        assert PARTIAL_DIR in partials[0].as_posix()
        assert not list((tmp_path / "cache").rglob(f"data/{SHARD}"))  # nothing half-way
        # "restart": a fresh resolve (new Mirror, as a new process makes) with the network up
        cut.broken, before = False, len(cut.ranges)
        path = resolve_dataset_path(url, tmp_path / "cache", policy=FAST, workers=1)
        asked = [_range_start(r) for r in cut.ranges[before:]]
        assert min(asked) == 3 * CHUNK  # the first three chunks were not asked for again
    assert not list((tmp_path / "cache").rglob("*.part"))
    a, b = open_dataset(path, verify="full").arrays(), open_dataset(lab / "ds").arrays()
    for k in b:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_damaged_partial_is_caught_by_the_checksum_and_refetched(lab: Path,
                                                                   tmp_path: Path) -> None:
    srv, cut = _serve(lab, ok=2)
    with srv:
        url = f"{srv.url}/d/lab/ds"
        with pytest.raises(Exception, match="download failed"):
            resolve_dataset_path(url, tmp_path / "cache", policy=FAST, workers=1)
        part = next((tmp_path / "cache").rglob("*.part"))
        data = bytearray(part.read_bytes())
        data[100] ^= 0xFF  # the disk (or a crash) damaged the kept bytes
        part.write_bytes(bytes(data))
        cut.broken = False
        path = resolve_dataset_path(url, tmp_path / "cache", policy=FAST, workers=1)
    a, b = open_dataset(path, verify="full").arrays(), open_dataset(lab / "ds").arrays()
    np.testing.assert_array_equal(a["states"], b["states"])


def test_a_partial_of_an_old_file_version_is_dropped(lab: Path, tmp_path: Path) -> None:
    srv, cut = _serve(lab, ok=2)
    with srv:
        url = f"{srv.url}/d/lab/ds"
        with pytest.raises(Exception, match="download failed"):
            resolve_dataset_path(url, tmp_path / "cache", policy=FAST, workers=1)
        assert list((tmp_path / "cache").rglob("*.part"))
        write_dataset(lab / "ds2", n=3, t=5)  # a different file under the same name
        for f in ("manifest.json", f"data/{SHARD}"):
            (lab / "ds" / f).write_bytes((lab / "ds2" / f).read_bytes())
        (lab / "ds" / "mcap" / "shard-00000.mcap").write_bytes(
            (lab / "ds2" / "mcap" / "shard-00000.mcap").read_bytes())
        cut.broken = False
        path = resolve_dataset_path(url, tmp_path / "cache", policy=FAST, workers=1)
    assert not list((tmp_path / "cache").rglob("*.part"))
    assert open_dataset(path, verify="full").n_episodes == 3


def test_a_missing_shard_is_not_found_at_once(lab: Path, tmp_path: Path) -> None:
    srv, cut = _serve(lab, ok=10**6)
    doc = json.loads((lab / "ds" / "manifest.json").read_text())
    (lab / "ds" / doc["shards"][0]["parquet"]["path"]).unlink()
    with srv:
        url = f"{srv.url}/d/lab/ds"
        with pytest.raises(RemoteNotFoundError) as exc:
            resolve_dataset_path(url, tmp_path / "cache",
                                 policy=RetryPolicy(attempts=4, backoff_s=0.2))
        assert str(exc.value).startswith(f"not found: {url}/data/{SHARD}")
        assert "attempts" not in str(exc.value)
        assert cut.paths[SHARD] == 1  # asked once, no retries
        with pytest.raises(RemoteNotFoundError, match=f"not found: {srv.url}/d/lab/nope"):
            resolve_dataset_path(f"{srv.url}/d/lab/nope", tmp_path / "c2")
