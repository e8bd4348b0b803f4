"""Benchmark `dlo-data serve` on loopback: episodes/s and MB/s for 1, 8 and 32 concurrent clients,
the loader's throughput reading through the service vs from local disk, and availability:
p50/p99 latency of small requests with 300 idle half-open connections held open and with 1,000
clients at once (every one must get a 200: queued, not refused), against the latency of one
client alone measured in the same run (the anchor).

The server runs as its own process (`python -m dlo_data.cli serve`, as a lab would start it) so
client threads and server do not share one interpreter lock. Every phase is bounded by a request
count and a time limit and the script stops by itself; traffic goes to 127.0.0.1 only.

    python benchmarks/serve.py                       # synthetic 300 episodes x 56 transitions
    python benchmarks/serve.py --dataset out/quick --seconds 5 --json bench-serve.json
    python benchmarks/serve.py --availability-only --concurrent 1000 --idle 300
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

HOST = "127.0.0.1"  # never anything else: this is a loopback benchmark


def make_dataset(root: Path, episodes: int, t: int) -> Path:
    from dlo_data import DatasetWriter
    from dlo_data.synthetic import random_episode

    with DatasetWriter(root, source={"kind": "benchmark"}, target_shard_bytes=8 << 20) as w:
        for e in range(episodes):
            w.add(random_episode(e, t=t, seed=11, source="sim" if e % 4 else "real",
                                 rope_id=("blue", "white")[e % 2]))
    return root


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def start_server(folder: Path, port: int, workers: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "dlo_data.cli", "serve", str(folder), "--host", HOST,
         "--port", str(port), "--log-level", "warning", "--workers", str(workers)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(f"http://{HOST}:{port}/api/health", timeout=1).read()
            return proc
        except OSError:
            if proc.poll() is not None:
                raise RuntimeError(proc.stderr.read().decode() if proc.stderr else "died") from None
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("server did not start in 30 s")


def load_phase(port: int, paths: list[str], clients: int, seconds: float,
               max_requests: int) -> dict[str, float]:
    """`clients` threads, one keep-alive connection each, GET random `paths` until a bound."""
    lock = threading.Lock()
    done = {"requests": 0, "bytes": 0, "errors": 0}
    stop_at = time.monotonic() + seconds

    def client(seed: int) -> None:
        rng = random.Random(seed)
        conn = http.client.HTTPConnection(HOST, port, timeout=30)
        try:
            while time.monotonic() < stop_at:
                with lock:
                    if done["requests"] >= max_requests:
                        return
                    done["requests"] += 1
                conn.request("GET", rng.choice(paths))
                r = conn.getresponse()
                body = r.read()
                with lock:
                    done["bytes"] += len(body)
                    done["errors"] += r.status != 200
        finally:
            conn.close()

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    return {"clients": clients, "requests": done["requests"], "errors": done["errors"],
            "seconds": wall, "per_s": done["requests"] / wall,
            "MB_per_s": done["bytes"] / wall / 1e6}


def _pct(xs: list[float], q: float) -> float:
    ys = sorted(xs)
    return ys[min(len(ys) - 1, int(q * len(ys)))] * 1000 if ys else float("nan")


async def _one_request(port: int, path: str, *, timeout: float = 120.0) -> tuple[int, float]:
    """(status, seconds from connect to the end of the response); status 0 = no answer."""
    t0 = time.perf_counter()
    try:
        r, w = await asyncio.wait_for(asyncio.open_connection(HOST, port), timeout)
        w.write(f"GET {path} HTTP/1.1\r\nHost: {HOST}:{port}\r\nConnection: close\r\n\r\n"
                .encode())
        data = await asyncio.wait_for(r.read(), timeout)
        w.close()
        status = int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/") else 0
    except (OSError, asyncio.TimeoutError, ValueError, IndexError):
        status = 0
    return status, time.perf_counter() - t0


def _summary(results: list[tuple[int, float]]) -> dict[str, Any]:
    lat = [t for _, t in results]
    codes: dict[str, int] = {}
    for c, _ in results:
        codes[str(c)] = codes.get(str(c), 0) + 1
    return {"requests": len(results), "status": codes, "p50_ms": _pct(lat, 0.50),
            "p99_ms": _pct(lat, 0.99), "max_ms": max(lat) * 1000 if lat else float("nan")}


async def _sequential(port: int, path: str, n: int) -> list[tuple[int, float]]:
    return [await _one_request(port, path) for _ in range(n)]


async def _idle_phase(port: int, path: str, idle: int, n: int,
                      linger_s: float) -> dict[str, Any]:
    """`idle` connections that never send a byte, then `n` requests beside them; then how many
    of the idle ones the server closed within `linger_s`."""
    held = [await asyncio.open_connection(HOST, port) for _ in range(idle)]
    out = _summary(await _sequential(port, path, n))

    async def closed(r: asyncio.StreamReader) -> bool:
        try:
            return await asyncio.wait_for(r.read(1), linger_s) == b""
        except asyncio.TimeoutError:
            return False
        except OSError:
            return True

    t0 = time.perf_counter()
    flags = await asyncio.gather(*(closed(r) for r, _ in held))
    out.update({"idle": idle, "idle_closed": int(sum(flags)),
                "idle_closed_within_s": round(time.perf_counter() - t0, 2)})
    for _, w in held:
        w.close()
    return out


async def _burst(port: int, path: str, clients: int) -> dict[str, Any]:
    """`clients` connections at once, one small request each."""
    t0 = time.perf_counter()
    res = await asyncio.gather(*(_one_request(port, path) for _ in range(clients)))
    out = _summary(list(res))
    out.update({"clients": clients, "wall_s": time.perf_counter() - t0})
    return out


def availability_phase(port: int, ds_id: str, concurrent: int, idle: int) -> dict[str, Any]:
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)  # client sockets are descriptors
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(hard, 1 << 16)), hard))
    try:
        from dlo_data.serve.protocol import HEADER_TIMEOUT_S
    except ImportError:  # an older dlo-data without request deadlines (for a before/after)
        HEADER_TIMEOUT_S = 10.0
    paths = {"health": "/api/health", "episode_page": f"/api/datasets/{ds_id}/episodes?limit=1"}
    out: dict[str, Any] = {}
    for name, path in paths.items():
        anchor = _summary(asyncio.run(_sequential(port, path, 200)))
        with_idle = asyncio.run(_idle_phase(port, path, idle, 200, HEADER_TIMEOUT_S + 5))
        burst = asyncio.run(_burst(port, path, concurrent))
        out[name] = {"anchor_one_client": anchor, "beside_idle": with_idle, "burst": burst,
                     "burst_p50_vs_anchor": burst["p50_ms"] / anchor["p50_ms"],
                     "burst_p99_vs_anchor": burst["p99_ms"] / anchor["p50_ms"]}
        print(f"availability {name:12s} one client: p50 {anchor['p50_ms']:.1f} ms p99 "
              f"{anchor['p99_ms']:.1f} ms | beside {idle} idle: p50 {with_idle['p50_ms']:.1f} "
              f"ms p99 {with_idle['p99_ms']:.1f} ms {with_idle['status']}, idle closed "
              f"{with_idle['idle_closed']}/{idle} within {with_idle['idle_closed_within_s']} s | "
              f"{concurrent} at once: p50 {burst['p50_ms']:.0f} ms p99 {burst['p99_ms']:.0f} ms "
              f"{burst['status']} in {burst['wall_s']:.1f} s", flush=True)
    return out


def loader_phase(local: Path, url: str, work: Path) -> dict[str, Any]:
    """Open + read every array: local folder vs through the service (cold cache, warm cache)."""
    from dlo_data import open_dataset
    from dlo_data.remote import resolve_dataset_path

    def read(path: Path) -> int:
        a = open_dataset(path).arrays()
        return int(a["transition_rows"].shape[0])

    out: dict[str, Any] = {}
    t0 = time.perf_counter()
    n = read(local)
    out["local_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    read(resolve_dataset_path(url, work / "cold"))
    out["http_cold_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    read(resolve_dataset_path(url, work / "cold"))
    out["http_warm_s"] = time.perf_counter() - t0
    out["transitions"] = n
    for k in ("local", "http_cold", "http_warm"):
        out[f"{k}_transitions_per_s"] = n / out[f"{k}_s"]
    try:
        from dlo_data.torch_data import TransitionDataset
    except Exception:  # torch missing: the arrays figures above still stand
        return out
    import torch

    def torch_pass(path: Path) -> float:
        ds = TransitionDataset(path, cache_dir=work / "columns")
        t0 = time.perf_counter()
        for start in range(0, len(ds), 1024):
            ds.batch(torch.arange(start, min(start + 1024, len(ds))))
        return time.perf_counter() - t0

    shutil.rmtree(work / "columns", ignore_errors=True)
    t0 = time.perf_counter()
    torch_pass(local)
    out["torch_local_first_epoch_s"] = time.perf_counter() - t0
    shutil.rmtree(work / "columns", ignore_errors=True)
    t0 = time.perf_counter()
    torch_pass(resolve_dataset_path(url, work / "torch-cold"))
    out["torch_http_cold_first_epoch_s"] = time.perf_counter() - t0
    out["torch_epoch_s"] = torch_pass(local)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, help="a dataset folder (default: synthetic)")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--transitions", type=int, default=56)
    ap.add_argument("--seconds", type=float, default=4.0, help="time bound of each load phase")
    ap.add_argument("--max-requests", type=int, default=4000, help="count bound of each phase")
    ap.add_argument("--clients", default="1,8,32")
    ap.add_argument("--server-workers", type=int, default=1, help="dlo-data serve --workers")
    ap.add_argument("--concurrent", type=int, default=1000, help="clients at once (availability)")
    ap.add_argument("--idle", type=int, default=300, help="idle connections held (availability)")
    ap.add_argument("--availability-only", action="store_true",
                    help="only the availability phase (idle connections, many clients)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="dlo-serve-bench-"))
    proc = None
    try:
        served = work / "served"
        if args.dataset:  # serve its parent folder, as a lab would
            local = args.dataset.resolve()
            served = local.parent
            ds_id = f"{served.name}/{local.name}"
        else:
            local = make_dataset(served / "ds", args.episodes, args.transitions)
            ds_id = "served/ds"
        from dlo_data.store.manifest import load_manifest

        m = load_manifest(local)
        port = free_port()
        proc = start_server(served, port, args.server_workers)
        ep_paths = [f"/api/datasets/{ds_id}/episodes/{e}?encoding=base64" for e in m.episodes.id]
        ep_json = [f"/api/datasets/{ds_id}/episodes/{e}" for e in m.episodes.id]
        shard_paths = [f"/d/{ds_id}/{s.parquet.path}" for s in m.shards]
        results: dict[str, Any] = {
            "machine": f"{os.cpu_count()} CPU(s), loopback",
            "server_workers": args.server_workers, "episodes": m.n_episodes,
            "transitions": m.n_transitions, "parquet_MB": sum(s.parquet.bytes for s in m.shards)
            / 1e6, "episodes_base64": [], "episodes_json": [], "shard_files": []}
        if args.availability_only:
            results["availability"] = availability_phase(port, ds_id, args.concurrent, args.idle)
            if args.json:
                args.json.write_text(json.dumps(results, indent=1))
            return
        # Warm-up: the first request touching a shard decodes it (reported, then not counted).
        t0 = time.perf_counter()
        for path in ep_paths[: args.max_requests]:
            urllib.request.urlopen(f"http://{HOST}:{port}{path}", timeout=60).read()
        results["first_touch_s"] = time.perf_counter() - t0
        print(f"warm-up: every episode once in {results['first_touch_s']:.2f} s", flush=True)
        for c in (int(x) for x in args.clients.split(",")):
            for key, paths in (("episodes_base64", ep_paths), ("episodes_json", ep_json),
                               ("shard_files", shard_paths)):
                r = load_phase(port, paths, c, args.seconds, args.max_requests)
                results[key].append(r)
                print(f"{key:16s} clients {c:3d}: {r['per_s']:8.1f} req/s "
                      f"{r['MB_per_s']:8.1f} MB/s  ({r['requests']} requests, "
                      f"{r['errors']} errors, {r['seconds']:.1f} s)", flush=True)
        results["availability"] = availability_phase(port, ds_id, args.concurrent, args.idle)
        results["loader"] = loader_phase(local, f"http://{HOST}:{port}/d/{ds_id}", work)
        for k, v in results["loader"].items():
            print(f"loader {k:32s} {v:12.3f}" if isinstance(v, float) else f"loader {k}: {v}")
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
