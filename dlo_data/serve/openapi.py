"""The OpenAPI 3.1 description of the service, written out by hand (small and stable)."""

from __future__ import annotations

from typing import Any

_DS = {"name": "dataset", "in": "path", "required": True,
       "description": "dataset id as listed by /api/datasets (may contain '/')",
       "schema": {"type": "string"}}
_JSON = {"application/json": {"schema": {"type": "object"}}}
_ERR = {"description": "error", "content": {"application/json": {"schema": {
    "type": "object", "properties": {"error": {"type": "string"}}}}}}


def _get(summary: str, params: list[dict[str, Any]] | None = None,
         content: dict[str, Any] | None = None, tag: str = "api") -> dict[str, Any]:
    return {"get": {
        "summary": summary, "tags": [tag], "parameters": params or [],
        "responses": {"200": {"description": "ok", "content": content or _JSON},
                      "401": _ERR, "403": _ERR, "404": _ERR, "421": _ERR, "422": _ERR,
                      "500": _ERR},
    }}


def _q(name: str, desc: str, typ: str = "string") -> dict[str, Any]:
    return {"name": name, "in": "query", "required": False, "description": desc,
            "schema": {"type": typ}}


def openapi_document(version: str) -> dict[str, Any]:
    binary = {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}
    return {
        "openapi": "3.1.0",
        "info": {
            "title": "dlo-data service", "version": version,
            "description": "Read-only access to rope (DLO) dynamics datasets: JSON API, the "
                           "shard files (HTTP Range requests) and a viewer at /. With a token, "
                           "send 'Authorization: Bearer T' (or ?token=T).",
        },
        "components": {"securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}},
        "security": [{}, {"bearer": []}],
        "paths": {
            "/api/health": _get("Liveness and version"),
            "/api/datasets": _get("Every served dataset with totals, sources and ropes"),
            "/api/datasets/{dataset}": _get("One dataset's summary", [_DS]),
            "/api/datasets/{dataset}/manifest": _get("The dataset's manifest.json", [_DS]),
            "/api/datasets/{dataset}/episodes": _get(
                "Episode index, filtered and paged; facets count sources and ropes",
                [_DS, _q("source", "only this source (e.g. sim, real)"),
                 _q("rope", "only this rope_id"), _q("recipe", "only this recipe_id"),
                 _q("offset", "first row of the page", "integer"),
                 _q("limit", "rows per page (default 1000, at most 100000)", "integer")]),
            "/api/datasets/{dataset}/episodes/{episode}": _get(
                "One episode: states (T+1, 70, 3), active (T, 2), index (T, 2), delta "
                "(T, 2, 2), timestamps; base64 = little-endian arrays {dtype, shape, data}",
                [_DS, {"name": "episode", "in": "path", "required": True,
                       "schema": {"type": "integer"}},
                 _q("encoding", "json (nested lists, default) or base64")]),
            "/api/datasets/{dataset}/stats": _get(
                "Action split, grasp-index histogram, delta and |delta| histograms (mm)", [_DS]),
            "/d/{dataset}/manifest.json": _get("The manifest file", [_DS], tag="files"),
            "/d/{dataset}/data/{shard}": _get(
                "A Parquet shard named in the manifest (may be in sub-folders, e.g. "
                "data/sim/train-00000-of-00001.parquet); supports Range requests",
                [_DS, {"name": "shard", "in": "path", "required": True,
                       "schema": {"type": "string"}}], binary, tag="files"),
            "/d/{dataset}/mcap/{shard}": _get(
                "An MCAP shard named in the manifest; supports Range requests",
                [_DS, {"name": "shard", "in": "path", "required": True,
                       "schema": {"type": "string"}}], binary, tag="files"),
            "/openapi.json": _get("This document", tag="meta"),
            "/": _get("The viewer page", content={"text/html": {}}, tag="meta"),
        },
    }
