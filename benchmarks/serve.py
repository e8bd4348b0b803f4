"""Benchmark `dlo-data serve` on loopback: episodes/s and MB/s for 1, 8 and 32 concurrent clients,
and the loader's throughput reading through the service vs from local disk.

The server runs as its own process (`python -m dlo_data.cli serve`, as a lab would start it) so
client threads and server do not share one interpreter lock. Every phase is bounded by a request
count and a time limit and the script stops by itself; traffic goes to 127.0.0.1 only.

    python benchmarks/serve.py                       # synthetic 300 episodes x 56 transitions
    python benchmarks/serve.py --dataset out/quick --seconds 5 --json bench-serve.json
"""

from __future__ import annotations

import argparse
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
