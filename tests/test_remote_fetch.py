"""A trainer reads a served dataset by URL: arrays equal the local ones, shards are verified and
cached, broken downloads are retried and a bad shard is never used, not even half of it."""

from __future__ import annotations

import importlib.util
import json
import logging
import shutil
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from _serve_helpers import served_folder

from dlo_data import DatasetWriter, open_dataset
from dlo_data.errors import DatasetCorruptError
from dlo_data.remote import (
    ChecksumMismatchError,
    DownloadError,
    RemoteError,
    RetryPolicy,
    open_remote_dataset,
    resolve_dataset_path,
)
from dlo_data.serve import BackgroundServer
from dlo_data.synthetic import random_episode
from dlo_data.validate import validate_dataset

FAST = RetryPolicy(attempts=4, backoff_s=0.01, chunk_bytes=32 << 10)


class Faults:
    """ASGI middleware: counts shard requests and breaks the first `times` of them."""

    def __init__(self, app, mode: str | None = None, times: int = 0) -> None:
        self.app, self.mode, self.times = app, mode, times
        self.requests: Counter[str] = Counter()
        self.injected = 0
        self._lock = threading.Lock()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or not scope["path"].endswith(".parquet"):
            return await self.app(scope, receive, send)
        with self._lock:
            self.requests[scope["path"].rsplit("/", 1)[-1]] += 1
            fault = self.mode if self.injected < self.times else None
            self.injected += fault is not None
        if fault == "status503":
            await send({"type": "http.response.start", "status": 503, "headers": []})
            await send({"type": "http.response.body", "body": b"busy"})
            return None
        first = True

        async def broken_send(msg):
            nonlocal first
            if msg["type"] == "http.response.body" and first and msg.get("body"):
                first = False
                body = msg["body"]
                if fault == "truncate":  # half the bytes, then the connection drops
                    await send({**msg, "body": body[: len(body) // 2], "more_body": True})
                    raise ConnectionResetError("fault injected: closed mid-file")
                if fault == "corrupt":  # right length, one byte wrong
                    body = bytes([body[0] ^ 0xFF]) + body[1:]
                    msg = {**msg, "body": body}
            await send(msg)

        return await self.app(scope, receive, broken_send if fault else send)


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    return served_folder(tmp_path_factory.mktemp("remote"))


def serve(lab: Path, **kw):
    holder: dict[str, Faults] = {}
    mode, times = kw.pop("mode", None), kw.pop("times", 0)

    def wrap(app):
        holder["f"] = Faults(app, mode, times)
        return holder["f"]

    srv = BackgroundServer([lab], wrap=wrap, log_level="critical", **kw)
    return srv, holder["f"]


def assert_same_arrays(a_root: Path, b_root: Path) -> None:
    a, b = open_dataset(a_root, verify="full").arrays(), open_dataset(b_root).arrays()
    assert a.keys() == b.keys()
    for k in b:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def no_temporaries(cache: Path) -> bool:
    return not [p for p in cache.rglob("*") if p.name.startswith(".tmp-")]


def test_open_through_http_equals_local(lab, tmp_path):
    srv, faults = serve(lab)
    with srv:
        paths = {}
        for ds_id, local in (("lab/quick", lab / "quick"), ("lab/real/part1",
                                                            lab / "real" / "part1")):
            path = paths[ds_id] = resolve_dataset_path(f"{srv.url}/d/{ds_id}", tmp_path / "cache")
            assert_same_arrays(path, local)
            assert validate_dataset(path).ok
            ep = open_dataset(path).episode(3)
            np.testing.assert_array_equal(ep.states, open_dataset(local).episode(3).states)
        n_shards = len(list((lab / "quick" / "data").glob("*.parquet")))
        assert n_shards >= 2
        assert not list((tmp_path / "cache").rglob("*.mcap"))  # MCAP only when asked for
        again = resolve_dataset_path(f"{srv.url}/d/lab/quick", tmp_path / "cache")
        assert again == paths["lab/quick"] and again != paths["lab/real/part1"]
        fetched = sum(faults.requests.values())
        resolve_dataset_path(f"{srv.url}/d/lab/quick", tmp_path / "cache")
        assert sum(faults.requests.values()) == fetched  # verified shards are not re-fetched
        with_mcap = resolve_dataset_path(f"{srv.url}/d/lab/quick", tmp_path / "m",
                                         with_mcap=True)
        assert len(list(with_mcap.glob("mcap/*.mcap"))) == n_shards
        assert validate_dataset(with_mcap).ok
    assert no_temporaries(tmp_path)


def test_lazy_remote_dataset_fetches_only_the_shard_it_reads(lab, tmp_path):
    srv, faults = serve(lab)
    with srv:
        ds = open_remote_dataset(f"{srv.url}/d/lab/quick", tmp_path / "cache")
        assert ds.n_episodes == 12 and not faults.requests
        local = open_dataset(lab / "quick")
        last = int(local.episode_ids[-1])
        np.testing.assert_array_equal(ds.episode(last).states, local.episode(last).states)
        assert len(faults.requests) == 1  # one shard fetched, the one holding that episode
        ds.source.prefetch()
        assert len(faults.requests) == len(local.manifest.shards)
        for e in local.episode_ids:
            np.testing.assert_array_equal(ds.episode(int(e)).delta, local.episode(int(e)).delta)


def test_token_is_sent_and_required(lab, tmp_path, monkeypatch):
    srv, _ = serve(lab, token="t0k")
    url = f"{srv.url}/d/lab/quick"
    with srv:
        monkeypatch.delenv("DLO_DATA_TOKEN", raising=False)
        with pytest.raises(DownloadError, match="access refused") as exc:
            resolve_dataset_path(url, tmp_path / "a", policy=FAST)
        assert url in str(exc.value)
        assert_same_arrays(resolve_dataset_path(url, tmp_path / "b", token="t0k"), lab / "quick")
        monkeypatch.setenv("DLO_DATA_TOKEN", "t0k")
        assert_same_arrays(resolve_dataset_path(url, tmp_path / "c"), lab / "quick")


@pytest.mark.parametrize("mode", ["truncate", "corrupt", "status503"])
def test_broken_download_is_retried(lab, tmp_path, mode):
    srv, faults = serve(lab, mode=mode, times=1)
    with srv:
        path = resolve_dataset_path(f"{srv.url}/d/lab/quick", tmp_path / "cache", policy=FAST,
                                    workers=1)
    assert faults.injected == 1
    assert_same_arrays(path, lab / "quick")
    assert no_temporaries(tmp_path)


def test_mid_file_close_resumes_instead_of_restarting(lab, tmp_path):
    srv, faults = serve(lab, mode="truncate", times=1)
    shard = lab / "quick" / "data" / "shard-00000.parquet"
    with srv:
        path = resolve_dataset_path(f"{srv.url}/d/lab/quick", tmp_path / "cache", policy=FAST,
                                    workers=1)
    chunks = -(-shard.stat().st_size // FAST.chunk_bytes)
    assert faults.requests["shard-00000.parquet"] == chunks + 1  # one chunk asked twice
    assert_same_arrays(path, lab / "quick")


@pytest.mark.parametrize("mode,error", [("corrupt", ChecksumMismatchError),
                                        ("truncate", DownloadError)])
def test_always_broken_shard_is_never_used(lab, tmp_path, mode, error):
    srv, faults = serve(lab, mode=mode, times=10**6)
    url = f"{srv.url}/d/lab/quick"
    with srv:
        with pytest.raises(error) as exc:
            resolve_dataset_path(url, tmp_path / "cache", policy=FAST, workers=1)
        assert f"{url}/data/shard-0000" in str(exc.value)
        assert set(faults.requests) == {"shard-00000.parquet"}  # the rest was called off
        assert faults.requests["shard-00000.parquet"] >= FAST.attempts
        assert not list((tmp_path / "cache").rglob("*.parquet"))  # nothing half-way
        assert no_temporaries(tmp_path)
        lazy = open_remote_dataset(url, tmp_path / "lazy", policy=FAST)
        with pytest.raises(error):
            lazy.episode(0)
        assert not list((tmp_path / "lazy").rglob("*.parquet"))


def test_offline_falls_back_to_a_complete_mirror(lab, tmp_path, caplog):
    srv, _ = serve(lab)
    with srv:
        url = f"{srv.url}/d/lab/real/part1"
        path = resolve_dataset_path(url, tmp_path / "cache")
    with caplog.at_level(logging.WARNING):
        again = resolve_dataset_path(url, tmp_path / "cache", policy=FAST)
    assert again == path and "using the cached manifest" in caplog.text
    assert_same_arrays(again, lab / "real" / "part1")


def test_mirror_follows_a_growing_dataset(tmp_path):
    src = tmp_path / "lab" / "grow"
    with DatasetWriter(src, source={"kind": "test"}, target_shard_bytes=60_000) as w:
        for e in range(4):
            w.add(random_episode(e, t=10, seed=5))
    srv, _ = serve(tmp_path / "lab")
    with srv:
        url = f"{srv.url}/d/lab/grow"
        assert_same_arrays(resolve_dataset_path(url, tmp_path / "cache"), src)
        with DatasetWriter(src, resume=True, target_shard_bytes=60_000) as w:
            for e in range(4, 9):
                w.add(random_episode(e, t=10, seed=5))
        path = resolve_dataset_path(url, tmp_path / "cache")
        assert open_dataset(path).n_episodes == 9
        assert_same_arrays(path, src)


def test_concurrent_resolvers_share_one_download(lab, tmp_path):
    srv, faults = serve(lab)
    with srv, ThreadPoolExecutor(8) as pool:
        url = f"{srv.url}/d/lab/quick"
        paths = list(pool.map(lambda _: resolve_dataset_path(url, tmp_path / "c"), range(8)))
    assert len(set(paths)) == 1
    n_shards = len(open_dataset(lab / "quick").manifest.shards)
    assert sum(faults.requests.values()) == n_shards  # each shard fetched exactly once
    assert_same_arrays(paths[0], lab / "quick")


def test_file_urls_and_unsafe_manifests(lab, tmp_path):
    assert_same_arrays(resolve_dataset_path((lab / "quick").as_uri(), tmp_path / "c"),
                       lab / "quick")
    assert resolve_dataset_path(lab / "quick") == lab / "quick"  # a path passes through
    evil = tmp_path / "evil"
    evil.mkdir()
    text = (lab / "quick" / "manifest.json").read_text()
    (evil / "manifest.json").write_text(text.replace('"data/shard-00000.parquet"',
                                                     '"data/../../../../etc/passwd"'))
    with pytest.raises(DatasetCorruptError, match="unsafe shard path"):
        resolve_dataset_path(evil.as_uri(), tmp_path / "c")
    with pytest.raises(DownloadError, match="not found"):
        resolve_dataset_path((tmp_path / "nothing").as_uri(), tmp_path / "c", policy=FAST)


def test_row_group_mode_reads_only_the_episode(tmp_path):
    src = tmp_path / "lab" / "big"
    with DatasetWriter(src, source={"kind": "test"}, row_group_bytes=30_000) as w:
        for e in range(40):
            w.add(random_episode(e, t=20, seed=2))
    size = (src / "data" / "shard-00000.parquet").stat().st_size
    srv, faults = serve(tmp_path / "lab")
    with srv:
        ds = open_remote_dataset(f"{srv.url}/d/lab/big", tmp_path / "c", fetch="row_group")
        local = open_dataset(src)
        for e in (0, 17, 39):
            np.testing.assert_array_equal(ds.episode(e).states, local.episode(e).states)
            np.testing.assert_array_equal(ds.episode(e).index, local.episode(e).index)
        reader = ds.source.readers[0]
        assert faults.requests["shard-00000.parquet"] == reader.file.requests == 4  # footer + 3
        assert sum(len(d) for _, d in reader.file._spans) < size / 2
        # bounded: decoded groups are an LRU, and a decoded group's bytes are not kept
        ds.source.groups.keep = 2
        for e in (5, 25, 39):
            ds.episode(e)
        assert len(ds.source.groups) <= 2
        held = sum(len(d) for _, d in reader.file._spans)
        n = reader.file.requests
        ds.episode(0)  # evicted long ago: fetched again, then its bytes dropped again
        assert reader.file.requests == n + 1
        assert sum(len(d) for _, d in reader.file._spans) <= held
        assert not list((tmp_path / "c").rglob("*.parquet"))  # nothing cached half-way
        a, b = ds.arrays(), local.arrays()  # whole-dataset reads fetch whole, verified shards
        np.testing.assert_array_equal(a["states"], b["states"])
    lying = tmp_path / "lying"
    shutil.copytree(src, lying)
    doc = json.loads((lying / "manifest.json").read_text())
    doc["episodes"]["row"][3], doc["episodes"]["row"][4] = (doc["episodes"]["row"][4],
                                                            doc["episodes"]["row"][3])
    (lying / "manifest.json").write_text(json.dumps(doc))
    ds = open_remote_dataset(lying.as_uri(), tmp_path / "c2", fetch="row_group")
    with pytest.raises(DatasetCorruptError, match="does not hold episode 3"):
        ds.episode(3)


def test_torch_datasets_read_a_served_dataset(lab, tmp_path):
    torch = pytest.importorskip("torch")
    from dlo_data.torch_data import TransitionDataset

    srv, _ = serve(lab)
    with srv:
        path = resolve_dataset_path(f"{srv.url}/d/lab/quick", tmp_path / "mirror")
    remote = TransitionDataset(path, cache_dir=tmp_path / "cols-remote")
    local = TransitionDataset(lab / "quick", cache_dir=tmp_path / "cols-local")
    assert len(remote) == len(local) == 240
    pos = torch.arange(len(local))
    a, b = remote.batch(pos), local.batch(pos)
    for k in b:
        assert torch.equal(a[k], b[k]), k


def test_any_fsspec_filesystem_works_like_an_object_store(lab, tmp_path):
    """memory:// stands in for s3:// and gs:// (same fsspec calls: cat_file with ranges)."""
    import fsspec

    mem = fsspec.filesystem("memory")
    for p in (lab / "quick").rglob("*"):
        if p.is_file():
            mem.pipe_file(f"/bucket/quick/{p.relative_to(lab / 'quick').as_posix()}",
                          p.read_bytes())
    try:
        assert_same_arrays(resolve_dataset_path("memory://bucket/quick", tmp_path / "c"),
                           lab / "quick")
    finally:
        mem.rm("/bucket", recursive=True)
    if importlib.util.find_spec("s3fs") is None:  # the error says what to install
        with pytest.raises(RemoteError, match="s3fs"):
            resolve_dataset_path("s3://bucket/quick", tmp_path / "c")


def test_open_dataset_and_torch_datasets_take_urls(lab, tmp_path, monkeypatch):
    """The user's story: pass the URL itself to open_dataset and to the torch datasets."""
    torch_data = pytest.importorskip("dlo_data.torch_data")
    monkeypatch.setenv("DLO_DATA_CACHE", str(tmp_path / "cache"))
    srv, _ = serve(lab)
    with srv:
        url = f"{srv.url}/d/lab/quick"
        remote = open_dataset(url, cache_dir=tmp_path / "cache")
        local = open_dataset(lab / "quick")
        np.testing.assert_array_equal(remote.episode(2).states, local.episode(2).states)
        a = torch_data.TransitionDataset(url, cache_dir=tmp_path / "cols")
        b = torch_data.TransitionDataset(lab / "quick", cache_dir=tmp_path / "cols2")
        assert len(a) == len(b)
        batch_a, batch_b = a[list(range(8))], b[list(range(8))]
        for k in ("state", "next_state", "action"):
            np.testing.assert_array_equal(batch_a[k].numpy(), batch_b[k].numpy(), err_msg=k)
