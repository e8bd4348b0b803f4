"""uvicorn's h11 protocol with the two deadlines it lacks, so idle or slow peers cannot pile up.

uvicorn closes a connection that stays silent `timeout_keep_alive` seconds *after a response*,
but a connection that never completes a request (opened and left idle, or sending its headers a
byte at a time) holds its socket for ever: 300 of them once made every request a 503. Here:

- request deadline: a connection must deliver complete request headers within
  `header_timeout_s` of opening (and of its previous response), or it is closed;
- stall deadline: a response whose peer stops reading (the write buffer stays full) is aborted
  after `stall_timeout_s`, so a slow reader cannot hold a response for ever.

A request in progress is never cut by the request deadline: a slow shard decode is the
server's time, not the client's.

Two more guards (issue 33). Request heads are limited to `MAX_HEADER_BYTES` for every client:
h11's `max_incomplete_event_size` only bounds a head that is still incomplete, so a fast client
sending 100 KB of headers in one packet got a 200; a head over the limit is answered 431 and
the connection closed. And a request that turns malformed after the app started on it (a bad
chunked body behind valid headers) used to get uvicorn's 400 and then a 40-line traceback in the
log, each time, when the app's own response met the closed h11 state: the app's sends are now
dropped once the 400 is out.
"""

from __future__ import annotations

import asyncio
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

HEADER_TIMEOUT_S = 10.0
STALL_TIMEOUT_S = 60.0
MAX_HEADER_BYTES = 16 << 10
_HEAD_END = b"\r\n\r\n"
_TOO_LARGE = (b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: text/plain\r\n"
              b"content-length: 31\r\nconnection: close\r\n\r\nrequest headers exceed 16 KiB\r\n")


class GuardedH11Protocol(H11Protocol):
    header_timeout_s: float = HEADER_TIMEOUT_S
    stall_timeout_s: float = STALL_TIMEOUT_S
    max_header_bytes: int = MAX_HEADER_BYTES

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._request_deadline: asyncio.TimerHandle | None = None
        self._stall_deadline: asyncio.TimerHandle | None = None
        self._head = bytearray()  # the request head so far (at most the limit + 4 bytes)

    # -- header size ------------------------------------------------------------------------
    def _head_too_large(self, data: bytes) -> bool:
        """Collect the head of the request being received; True once it passes the limit."""
        if self.conn.their_state is not h11.IDLE:
            return False
        room = self.max_header_bytes + len(_HEAD_END) - len(self._head)
        self._head += data[:max(room, 0)]
        end = self._head.find(_HEAD_END)
        return end > self.max_header_bytes or (end < 0 and len(self._head) > self.max_header_bytes)

    def send_400_response(self, msg: str) -> None:
        cycle = self.cycle
        if cycle is not None and not cycle.response_complete:
            cycle.disconnected = True  # the app's later sends are dropped, not a traceback
            cycle.message_event.set()
            if cycle.response_started:  # too late for a status line: just close
                self.transport.close()
                return
        try:
            super().send_400_response(msg)
        except h11.LocalProtocolError:
            self.transport.close()

    # -- request deadline -------------------------------------------------------------------
    def _arm_request_deadline(self) -> None:
        self._cancel(self._request_deadline)
        self._request_deadline = self.loop.call_later(self.header_timeout_s,
                                                      self._request_timed_out)

    def _request_timed_out(self) -> None:
        self._request_deadline = None
        busy = self.cycle is not None and not self.cycle.response_complete
        if busy or self.conn.their_state is not h11.IDLE or self.transport.is_closing():
            return
        self._close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_request_deadline()

    def data_received(self, data: bytes) -> None:
        if self._head_too_large(data):
            self._cancel(self._request_deadline)
            self.transport.write(_TOO_LARGE)
            self.transport.close()
            return
        super().data_received(data)
        if self._request_deadline is not None and self.conn.their_state is not h11.IDLE:
            self._cancel(self._request_deadline)  # headers complete: the request runs
            self._request_deadline = None

    def on_response_complete(self) -> None:
        self._head.clear()  # the next request's head starts now
        if not self.transport.is_closing():
            self._arm_request_deadline()  # before super(): it may start a pipelined request
        super().on_response_complete()

    # -- stall deadline ---------------------------------------------------------------------
    def pause_writing(self) -> None:
        super().pause_writing()
        self._cancel(self._stall_deadline)
        self._stall_deadline = self.loop.call_later(self.stall_timeout_s, self._stalled)

    def resume_writing(self) -> None:
        super().resume_writing()
        self._cancel(self._stall_deadline)
        self._stall_deadline = None

    def _stalled(self) -> None:
        self._stall_deadline = None
        if not self.transport.is_closing():
            self.transport.abort()

    # -- both -------------------------------------------------------------------------------
    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel(self._request_deadline)
        self._cancel(self._stall_deadline)
        self._request_deadline = self._stall_deadline = None
        super().connection_lost(exc)

    def _close(self) -> None:
        try:
            self.conn.send(h11.ConnectionClosed())
        except h11.LocalProtocolError:
            pass
        self.transport.close()

    @staticmethod
    def _cancel(handle: asyncio.TimerHandle | None) -> None:
        if handle is not None:
            handle.cancel()


def protocol_with(header_timeout_s: float, stall_timeout_s: float) -> type[GuardedH11Protocol]:
    """The protocol class with other deadlines (tests use short ones)."""
    if (header_timeout_s, stall_timeout_s) == (HEADER_TIMEOUT_S, STALL_TIMEOUT_S):
        return GuardedH11Protocol
    return type("GuardedH11Protocol", (GuardedH11Protocol,),
                {"header_timeout_s": header_timeout_s, "stall_timeout_s": stall_timeout_s})
