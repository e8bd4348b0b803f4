"""ASGI middleware: the optional access token on every route, and read-only methods.

The token is accepted as `Authorization: Bearer T`, as `?token=T` (opening the viewer from a
link) or as the cookie that a successful `?token=` sets, so the page's own requests pass too.
Tokens are compared in constant time.
"""

from __future__ import annotations

import hmac
import json
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qs

TOKEN_ENV = "DLO_DATA_SERVE_TOKEN"
COOKIE = "dlo_data_token"
_SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"content-security-policy",
     b"default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'"),
]

Scope = dict[str, Any]


async def _send_json(send: Any, status: int, body: dict[str, Any],
                     extra: list[tuple[bytes, bytes]] | None = None) -> None:
    data = json.dumps(body).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]
    await send({"type": "http.response.start", "status": status,
                "headers": headers + (extra or []) + _SECURITY_HEADERS})
    await send({"type": "http.response.body", "body": data})


def _presented(scope: Scope) -> tuple[str | None, bool]:
    """(token the client presented, whether it came from the query string)."""
    headers = dict(scope.get("headers") or [])
    auth = headers.get(b"authorization", b"").decode("latin-1")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip(), False
    q = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token")
    if q:
        return q[0], True
    raw = headers.get(b"cookie", b"").decode("latin-1")
    if raw:
        c = SimpleCookie()
        try:
            c.load(raw)
        except Exception:
            return None, False
        if COOKIE in c:
            return c[COOKIE].value, False
    return None, False


class GuardMiddleware:
    """Refuse writes (405) and, when a token is set, anything without it (401)."""

    def __init__(self, app: Any, token: str | None = None) -> None:
        self.app = app
        self.token = token or None

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if scope["method"] not in ("GET", "HEAD"):
            await _send_json(send, 405, {"error": "this service is read-only"},
                             [(b"allow", b"GET, HEAD")])
            return
        set_cookie = False
        if self.token is not None:
            given, from_query = _presented(scope)
            if given is None or not hmac.compare_digest(given.encode(), self.token.encode()):
                await _send_json(send, 401, {"error": "missing or wrong access token"},
                                 [(b"www-authenticate", b'Bearer realm="dlo-data"')])
                return
            set_cookie = from_query

        async def send_wrapped(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", [])) + _SECURITY_HEADERS
                if set_cookie:
                    headers.append((b"set-cookie", f"{COOKIE}={self.token}; HttpOnly; "
                                    "SameSite=Strict; Path=/".encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_wrapped)
