"""The ASGI application of `dlo-data serve`: JSON API, shard files, OpenAPI, viewer.

Routes (all GET/HEAD; see `openapi.py` for the full description):

    /                                   the viewer page
    /api/datasets                       every served dataset
    /api/datasets/{id}                  one dataset's summary
    /api/datasets/{id}/manifest         its manifest.json
    /api/datasets/{id}/episodes         episode index, ?source=&rope=&recipe=&offset=&limit=
    /api/datasets/{id}/episodes/{e}     one episode's states and actions, ?encoding=json|base64
    /api/datasets/{id}/stats            action split, grasp-index and delta histograms
    /d/{id}/manifest.json, /d/{id}/data/**.parquet, /d/{id}/mcap/**.mcap
                                        the files themselves (Range requests), the URL that
                                        `open_dataset("http://.../d/{id}")` reads
    /openapi.json                       OpenAPI 3.1 description

Endpoints are plain functions: Starlette runs them in its thread pool, so a slow shard decode
never blocks the event loop; requests beyond the pool's threads wait their turn (queued, never
refused). Errors are JSON `{"error": ...}` naming the dataset, file and episode: 404 nothing
there, 403 a file the server will not hand out (unsafe manifest path, symlink out of the
dataset), 421 a foreign Host, 422 damaged data (e.g. NaN in an episode). Anything unexpected is
a 500 with one log line (the traceback only at debug level), never a page of traceback.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Route

from dlo_data import __version__
from dlo_data.errors import DloDataError
from dlo_data.serve.auth import GuardMiddleware, check_token
from dlo_data.serve.catalog import Catalog, NotFound, Refused
from dlo_data.serve.hosts import HostPolicy
from dlo_data.serve.openapi import openapi_document
from dlo_data.serve.payloads import dataset_summary, episode_list, episode_payload, stats_payload

STATIC_FILES = {"index.html": "text/html", "viewer.js": "text/javascript",
                "viewer.css": "text/css"}
MAX_PAGE = 100_000
log = logging.getLogger(__name__)


def _static_dir() -> Path:
    return Path(str(resources.files("dlo_data.serve") / "static"))


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _int(request: Request, name: str, default: int, lo: int, hi: int) -> int:
    raw = request.query_params.get(name)
    if raw is None:
        return default
    try:
        v = int(raw)
    except ValueError:
        raise HTTPException(400, f"{name} must be an integer") from None
    if not lo <= v <= hi:
        raise HTTPException(400, f"{name} must be in [{lo}, {hi}]")
    return v


class _JsonErrors:
    """Unexpected exceptions become a JSON 500 and one log line, not a traceback per request."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        started = False

        async def tracking_send(message: dict[str, Any]) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:
            if scope["type"] != "http" or started:
                raise
            log.error("%s %s: internal error %s: %s", scope.get("method"), scope.get("path"),
                      type(exc).__name__, exc)
            log.debug("traceback", exc_info=True)
            await _error(500, f"internal error ({type(exc).__name__}); see the server log")(
                scope, receive, send)


def build_app(roots: Sequence[str | Path], *, token: str | None = None,
              catalog: Catalog | None = None, hosts: HostPolicy | None = None) -> Starlette:
    """The service over the served folders `roots`; `token` protects every route.

    `hosts` says which Host headers are answered (default: those of a loopback bind).
    """
    token = check_token(token)  # refused now, not on the first request
    cat = catalog or Catalog([Path(r) for r in roots])

    def index(request: Request) -> Response:
        return FileResponse(_static_dir() / "index.html", media_type="text/html")

    def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC_FILES:
            return _error(404, "no such viewer file")
        return FileResponse(_static_dir() / name, media_type=STATIC_FILES[name])

    def health(request: Request) -> Response:
        return JSONResponse({"ok": True, "version": __version__})

    def openapi(request: Request) -> Response:
        return JSONResponse(openapi_document(__version__))

    def datasets(request: Request) -> Response:
        out = []
        for ds in cat.datasets():
            try:
                out.append(dataset_summary(ds.id, cat.manifest(ds)))
            except Exception as exc:  # one bad dataset is skipped, never a 500 for all
                why = exc.reason if isinstance(exc, DloDataError) else (
                    f"unreadable ({type(exc).__name__})")
                cat.warn_once(ds.id, f"skipped: {why}")
                out.append({"id": ds.id, "error": why, "url": f"/d/{ds.id}"})
        return JSONResponse({"datasets": out})

    def dataset_route(request: Request) -> Response:
        ds, rest = cat.split(request.path_params["rest"])
        m = cat.manifest(ds)
        if rest == "":
            summary = dataset_summary(ds.id, m)
            warnings = cat.warnings(ds)
            if warnings:
                summary["warnings"] = warnings
            return JSONResponse(summary)
        if rest == "manifest":
            return FileResponse(cat.file(ds, "manifest.json"), media_type="application/json")
        if rest == "stats":
            return JSONResponse(stats_payload(ds.id, m))
        if rest == "episodes":
            q = request.query_params
            return JSONResponse(episode_list(
                m, source=q.get("source") or None, rope=q.get("rope") or None,
                recipe=q.get("recipe") or None,
                offset=_int(request, "offset", 0, 0, 1 << 40),
                limit=_int(request, "limit", 1000, 1, MAX_PAGE)))
        parts = rest.split("/")
        if len(parts) == 2 and parts[0] == "episodes":
            try:
                eid = int(parts[1])
            except ValueError:
                return _error(400, "episode id must be an integer")
            encoding = request.query_params.get("encoding", "json")
            if encoding not in ("json", "base64"):
                return _error(400, "encoding must be json or base64")
            if eid not in cat.episode_ids(ds):
                return _error(404, f"no episode {eid} in {ds.id}")
            opened, lock = cat.open(ds)
            with lock:  # first touch of a shard decodes it; one thread at a time
                ep = opened.episode(eid, diagnostics=False)
            return JSONResponse(episode_payload(ds.id, ep, encoding))
        return _error(404, f"no route {rest!r} under dataset {ds.id}")

    def files(request: Request) -> Response:
        ds, rel = cat.split(request.path_params["rest"])
        if rel == "":
            return RedirectResponse(f"/api/datasets/{ds.id}")
        path = cat.file(ds, rel)
        media = "application/json" if rel.endswith(".json") else "application/octet-stream"
        return FileResponse(path, media_type=media, headers={"cache-control": "no-cache"})

    def public(exc: Exception) -> str:
        """The error as the client should read it: dataset-relative file, episode, step."""
        if not isinstance(exc, DloDataError):
            return str(exc)
        where = [w for w in (cat.public(exc.file),) if w]
        if exc.episode is not None:
            where.append(f"episode {exc.episode}")
        if exc.step is not None:
            where.append(f"step {exc.step}")
        return f"{', '.join(where)}: {exc.reason}" if where else exc.reason

    async def not_found(request: Request, exc: Exception) -> Response:
        return _error(404, exc.reason if isinstance(exc, DloDataError) else str(exc))

    async def refused(request: Request, exc: Exception) -> Response:
        log.warning("refused %s: %s", request.url.path, public(exc))
        return _error(403, public(exc))

    async def bad_data(request: Request, exc: Exception) -> Response:
        msg = public(exc)
        log.warning("%s: %s", request.url.path, msg)
        return _error(422, msg)

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HTTPException)
        return _error(exc.status_code, str(exc.detail))

    routes = [
        Route("/", index),
        Route("/static/{name}", static),
        Route("/api", health),
        Route("/api/health", health),
        Route("/openapi.json", openapi),
        Route("/api/datasets", datasets),
        Route("/api/datasets/{rest:path}", dataset_route),
        Route("/d/{rest:path}", files),
    ]
    handlers: dict[Any, Any] = {NotFound: not_found, Refused: refused, DloDataError: bad_data,
                                HTTPException: http_error}
    return Starlette(routes=routes, exception_handlers=handlers,
                     middleware=[Middleware(_JsonErrors),
                                 Middleware(GuardMiddleware, token=token, hosts=hosts)])
