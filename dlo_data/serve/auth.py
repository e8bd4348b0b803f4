"""ASGI middleware: Host check, read-only methods and the optional access token on every route.

The token is accepted as `Authorization: Bearer T`, as `?token=T` (opening the viewer from a
link) or as the cookie that a successful `?token=` sets, so the page's own requests pass too.
Tokens are compared in constant time. A token must be printable ASCII without spaces, quotes,
commas, semicolons or backslashes: those are the characters that travel unchanged in a header,
a cookie and a query string; anything else is refused when the server starts
(`check_token`), not by every request failing. The Host check (`hosts.py`) comes first, so a
DNS-rebinding page never reaches a route, token or not.
"""

from __future__ import annotations

import hmac
import json
import re
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qs

from dlo_data.serve.hosts import HostPolicy

TOKEN_ENV = "DLO_DATA_SERVE_TOKEN"
COOKIE = "dlo_data_token"
_SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"content-security-policy",
     b"default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'"),
]

Scope = dict[str, Any]
_TOKEN_CHARS = re.compile(r'^[!#-+\--:<-\[\]-~]+$')  # 0x21-0x7e without " , ; \


def check_token(token: str | None, *, where: str = "token") -> str | None:
    """The token itself when it can travel in a header and a cookie; `DloDataError` if not.

    The error says which character (by position, never the token itself) is the problem.
    """
    from dlo_data.errors import DloDataError

    if token is None or token == "":
        return None
    if _TOKEN_CHARS.match(token):
        return token
    pos, ch = next((i, c) for i, c in enumerate(token) if not _TOKEN_CHARS.match(c))
    what = "non-ASCII" if ord(ch) > 0x7E else ("a space" if ch == " " else
                                              "a control character" if ord(ch) < 0x20
                                              else repr(ch))
    raise DloDataError(f"the access token has {what} at character {pos + 1}; use printable "
                       "ASCII without spaces, quotes, commas, semicolons or backslashes "
                       "(e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')",
                       file=where)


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
    # a token holds no spaces, so a '+' in ?token= is a plus (base64 tokens), not a space
    qs = scope.get("query_string", b"").decode("latin-1").replace("+", "%2B")
    q = parse_qs(qs).get("token")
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
    """Refuse foreign Host names (421), writes (405) and, with a token, requests without (401)."""

    def __init__(self, app: Any, token: str | None = None,
                 hosts: HostPolicy | None = None) -> None:
        self.app = app
        self.token = check_token(token)
        self.hosts = hosts or HostPolicy.for_bind("127.0.0.1")

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        host = dict(scope.get("headers") or []).get(b"host")
        if not self.hosts.allows(None if host is None else host.decode("latin-1")):
            shown = host.decode("latin-1")[:80] if host else ""
            await _send_json(send, 421, {"error": f"Host {shown!r} is not an address of this "
                                         "server (DNS rebinding?); start it with "
                                         "--allowed-hosts to answer that name"})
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
