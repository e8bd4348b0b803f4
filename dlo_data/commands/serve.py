"""`dlo-data serve`: share the datasets of one lab machine over HTTP (API, files, viewer)."""

from __future__ import annotations

import ipaddress
import os
import socket
from pathlib import Path

import typer

HELP = """Serve the datasets under PATH... over HTTP: JSON API, shard files, viewer.

How a lab uses it. The machine that holds the datasets runs:

    dlo-data serve /data/rope --host 0.0.0.0 --token "$(cat ~/.dlo-token)"

Every folder with a manifest.json below a PATH is a dataset; its id is the
PATH's name plus the relative folder, e.g. rope/sim/forwarddlo.

People open http://HOST:8642/?token=T in a browser: datasets and episodes,
filters by source and rope, episode playback, action split and delta
histograms.

Trainers open the dataset by URL, e.g.
open_dataset("http://HOST:8642/d/rope/sim/forwarddlo") with DLO_DATA_TOKEN=T
set. Shards are fetched once into a local cache ($DLO_DATA_CACHE/remote,
default ~/.cache/dlo-data/remote) and each is checked against the manifest's sha256.

Scripts use the JSON API under /api (described at /openapi.json) or fetch the
files under /d/ID/ with HTTP Range requests.

The service is read-only (GET and HEAD). Only manifest.json and the shards a
manifest names are handed out; symlinks out of a served folder are refused.
Without --token (or DLO_DATA_SERVE_TOKEN) anyone who can reach the port can
read: keep --host 127.0.0.1 or set a token before binding another address.
"""


def serve(
    paths: list[Path] = typer.Argument(..., metavar="PATH",
                                       help="Folders to serve (datasets are found below)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to bind; 0.0.0.0 for a lab "
                             "network (set a token)."),
    port: int = typer.Option(8642, "--port", min=1, max=65535, help="TCP port."),
    token: str = typer.Option(None, "--token", envvar="DLO_DATA_SERVE_TOKEN",
                              help="Access token required on every request (Bearer header, "
                                   "?token= or the viewer's cookie)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Server processes sharing the "
                                "port (about one per core for many clients)."),
    log_level: str = typer.Option("info", "--log-level", help="uvicorn log level."),
) -> None:
    try:
        from dlo_data.serve.catalog import Catalog
        from dlo_data.serve.runner import run
    except ModuleNotFoundError as exc:
        from dlo_data.errors import MissingDependencyError

        raise MissingDependencyError(f"dlo-data serve needs {exc.name}; install starlette and "
                                     "uvicorn (pip install -e '.[serve]')") from exc
    from dlo_data.errors import DloDataError

    cat = Catalog(list(paths))  # refuses a path that is not a folder
    found = cat.datasets()
    if not found:
        raise DloDataError(f"no datasets (folders with a manifest.json) under "
                           f"{', '.join(str(p) for p in paths)}")
    _check_port_free(host, port)
    try:
        public = not ipaddress.ip_address(host).is_loopback
    except ValueError:
        public = host not in ("localhost",)
    if public and not token:
        typer.secho(f"warning: serving on {host} without a token: anyone who can reach port "
                    f"{port} can read these datasets", fg="yellow", err=True)
    shown_host = socket.gethostname() if host in ("0.0.0.0", "::") else host
    base = f"http://{shown_host}:{port}"
    typer.echo(f"dlo-data serve: {len(found)} dataset(s) under "
               f"{', '.join(str(p) for p in paths)}")
    for ds in found[:20]:
        typer.echo(f"  {base}/d/{ds.id}")
    if len(found) > 20:
        typer.echo(f"  ... and {len(found) - 20} more ({base}/api/datasets)")
    shown = "?token=..." if token else ""
    typer.echo(f"viewer: {base}/{shown}   API: {base}/openapi.json")
    run(list(paths), host=host, port=port, token=token or os.environ.get("DLO_DATA_SERVE_TOKEN"),
        log_level=log_level, workers=workers)


def _check_port_free(host: str, port: int) -> None:
    """Fail before printing any URL when the address is taken (uvicorn would fail after)."""
    from dlo_data.errors import DloDataError

    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
            probe.bind((host, port))
    except OSError as exc:
        raise DloDataError(f"--host {host} --port {port}: cannot bind ({exc.strerror}); "
                           "choose another --port") from exc


def register(app: typer.Typer) -> None:
    app.command("serve", help=HELP)(serve)
