"""Which `Host` headers the service answers: the defence against DNS rebinding.

A web page on `evil.example` can make its own name resolve to 127.0.0.1 and then read a
loopback server from the victim's browser, because the browser thinks it is talking to
`evil.example`; the request still carries `Host: evil.example`. So the server answers only Host
names that are an address it is bound to: for a loopback bind, `localhost` and loopback IPs; for
a specific IP, that IP; for a wildcard bind (0.0.0.0, ::), any IP literal and this machine's
host names. Anything else must be named with `--allowed-hosts` (`*` turns the check off).
An IP literal cannot be rebound, so IPs are never the risk; names are.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from collections.abc import Iterable
from dataclasses import dataclass


def _ip(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(text)
    except ValueError:
        return None


def host_name_of(header: str) -> str:
    """'Example.org:8642' -> 'example.org'; '[::1]:8642' -> '::1'."""
    h = header.strip().lower()
    if h.startswith("["):
        return h[1:].split("]", 1)[0]
    if h.count(":") == 1:
        h = h.split(":", 1)[0]
    return h.rstrip(".")


# a port 0..65535 (99999 passed before the issue 33 re-run: five digits are not a port)
_PORT = r"(?::(?:[0-9]{1,4}|[0-5][0-9]{4}|6[0-4][0-9]{3}|65[0-4][0-9]{2}|655[0-2][0-9]|6553[0-5]))?"
_BRACKETED = re.compile(r"\[([0-9a-f:.]+)\]" + _PORT)
_NAME = re.compile(r"([a-z0-9_]([a-z0-9_.-]*[a-z0-9_.])?)" + _PORT)


def parse_host_header(header: str) -> str | None:
    """The host a `Host` header names, or None when it is not a well-formed `host[:port]`
    (RFC 9110 / 3986). Strict where `host_name_of` is lenient: `[::1` (no closing bracket) and
    `[::1]evil` (junk after it) passed as loopback before issue 33; a bare `::1` (IPv6 without
    brackets) and an empty host are refused too."""
    h = header.strip().lower()
    m = _BRACKETED.fullmatch(h)
    if m is not None:
        ip = _ip(m.group(1))
        return str(ip) if isinstance(ip, ipaddress.IPv6Address) else None
    m = _NAME.fullmatch(h)
    return m.group(1).rstrip(".") if m is not None else None


@dataclass(frozen=True)
class HostPolicy:
    names: frozenset[str]
    ips: frozenset[str]  # exact IP literals allowed
    any_ip: bool = False
    loopback_ips: bool = False
    allow_all: bool = False

    @classmethod
    def for_bind(cls, host: str, allowed: Iterable[str] = ()) -> HostPolicy:
        extra = {host_name_of(a) for a in allowed if a.strip()}
        allow_all = "*" in extra
        names = {"localhost", *(e for e in extra if _ip(e) is None and e != "*")}
        ips = {str(_ip(e)) for e in extra if _ip(e) is not None}
        bound = _ip(host_name_of(host)) if host else None
        if host in ("", "0.0.0.0", "::"):
            names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
            return cls(frozenset(names), frozenset(ips), any_ip=True, allow_all=allow_all)
        if bound is None:  # bound by name: that name (and what the machine calls itself)
            names |= {host_name_of(host), socket.gethostname().lower(),
                      socket.getfqdn().lower()}
            return cls(frozenset(names), frozenset(ips), any_ip=True, allow_all=allow_all)
        if bound.is_loopback:
            return cls(frozenset(names), frozenset(ips), loopback_ips=True, allow_all=allow_all)
        names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
        return cls(frozenset(names), frozenset(ips | {str(bound)}), allow_all=allow_all)

    def allows(self, header: str | None) -> bool:
        if self.allow_all or header is None:  # HTTP/1.0 without Host: no browser sends that
            return True
        name = parse_host_header(header)
        if name is None:
            return False
        ip = _ip(name)
        if ip is None:
            return name in self.names
        return (self.any_ip or str(ip) in self.ips
                or (self.loopback_ips and ip.is_loopback))
