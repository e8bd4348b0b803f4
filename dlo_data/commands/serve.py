"""`dlo-data serve`: share the datasets of one lab machine over HTTP (API, files, viewer)."""

from __future__ import annotations

import ipaddress
import os
import socket
from pathlib import Path
from typing import Literal

import typer

LogLevel = Literal["critical", "error", "warning", "info", "debug", "trace"]  # uvicorn's

HELP = """Serve the datasets under PATH... over HTTP: JSON API, shard files, viewer.

How a lab uses it. The machine that holds the datasets runs:

    dlo-data serve /data/rope --host 0.0.0.0 --token-file ~/.dlo-token

(make the token once: python -c "import secrets; print(secrets.token_urlsafe(32))"
> ~/.dlo-token; chmod 600 ~/.dlo-token). The token can also come from the
environment variable DLO_DATA_SERVE_TOKEN. --token T works too but puts the
token where every user of the machine can read it (ps, /proc): avoid it.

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
manifest names (under data/ and mcap/) are handed out; a manifest naming any
other path, or a shard that is a symlink out of its dataset folder, is refused.
Without a token anyone who can reach the port can read: keep --host 127.0.0.1
or set a token before binding another address. Requests whose Host header is
not an address of this server are refused (421), so a web page cannot reach a
loopback server by DNS rebinding; name extra host names with --allowed-hosts.
Idle connections are closed (10 s to send a request, 5 s between requests);
busy moments queue requests rather than refusing them.
"""


def serve(
    paths: list[Path] = typer.Argument(..., metavar="PATH",
                                       help="Folders to serve (datasets are found below)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to bind; 0.0.0.0 for a lab "
                             "network (set a token)."),
    port: int = typer.Option(8642, "--port", min=1, max=65535, help="TCP port."),
    token_file: Path = typer.Option(None, "--token-file", help="File holding the access token "
                                    "required on every request (Bearer header, ?token= or the "
                                    "viewer's cookie); or set DLO_DATA_SERVE_TOKEN."),
    token: str = typer.Option(None, "--token", help="The access token itself (visible to "
                              "every user in ps: prefer --token-file)."),
    allowed_hosts: str = typer.Option("", "--allowed-hosts", help="Comma-separated extra Host "
                                      "names to answer (e.g. a DNS alias); '*' answers any."),
    workers: int = typer.Option(1, "--workers", min=1, help="Server processes sharing the "
                                "port (about one per core for many clients)."),
    log_level: LogLevel = typer.Option("info", "--log-level", help="uvicorn log level."),
) -> None:
    from dlo_data.commands.extras import require

    require("serve", "starlette", "uvicorn")
    from dlo_data.errors import DloDataError
    from dlo_data.serve.catalog import Catalog
    from dlo_data.serve.runner import run

    token = _token(token_file, token)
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
    run(list(paths), host=host, port=port, token=token, log_level=log_level, workers=workers,
        allowed_hosts=[h.strip() for h in allowed_hosts.split(",") if h.strip()])


def _token(token_file: Path | None, token: str | None) -> str | None:
    """The token from --token-file, --token or DLO_DATA_SERVE_TOKEN (one of them), checked."""
    from dlo_data.errors import DloDataError
    from dlo_data.serve.auth import TOKEN_ENV, check_token

    if token_file is not None and token:
        raise DloDataError("give --token-file or --token, not both")
    if token_file is not None:
        try:
            text = token_file.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise DloDataError(f"cannot read the token file ({exc})", file=str(token_file)) from exc
        if not text:
            raise DloDataError("the token file is empty", file=str(token_file))
        if token_file.stat().st_mode & 0o077:
            typer.secho(f"warning: {token_file} is readable by other users; chmod 600 it",
                        fg="yellow", err=True)
        return check_token(text, where=str(token_file))
    if token:
        typer.secho("warning: --token is visible to every user of this machine (ps, /proc); "
                    "use --token-file or DLO_DATA_SERVE_TOKEN", fg="yellow", err=True)
        return check_token(token, where="--token")
    return check_token(os.environ.get(TOKEN_ENV) or None, where=TOKEN_ENV)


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
