"""HTTP connections that cannot hold the server: a header deadline and a connection cap,
and the refusals of requests h11 cannot parse in the service's one JSON error shape.

uvicorn closes idle keep-alive connections but gives a connection that never finishes
its request line and headers all the time it wants, and accepts connections until the
process runs out of file descriptors (then /readyz, /metrics and new gRPC streams fail
too). Here a connection has `header_timeout` seconds to send each request's headers, and
past `max_connections` the connection idle longest (no request in progress) is closed to
make room: a flood of idle or half-sent connections cannot keep a probe out.
"""
from __future__ import annotations

import asyncio
import json
import resource
import time
from collections import OrderedDict

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol


def raise_file_limit() -> int:
    """The soft limit on open files raised to the hard one; the limit in force."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):
            pass
    return soft


class Guard:
    """The settings and the open connections of one HTTP server, oldest first."""

    def __init__(self, header_timeout: float, max_connections: int, linger: float):
        self.header_timeout, self.max_connections, self.linger = header_timeout, max_connections, linger
        self.open: OrderedDict[GuardedH11, float] = OrderedDict()
        self.evicted = 0

    def protocol(self):
        guard = self

        class Protocol(GuardedH11):
            pass

        Protocol.guard = guard
        return Protocol


class GuardedH11(H11Protocol):
    guard: Guard

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self.broken: h11.RemoteProtocolError | None = None
        self.lingering = False  # refused: what comes is dropped until the close (_linger)
        parse = self.conn.next_event

        def next_event():  # what h11 found wrong, kept for the refusal (uvicorn drops it)
            try:
                return parse()
            except h11.RemoteProtocolError as e:
                self.broken = e
                raise
        self.conn.next_event = next_event
        g = self.guard
        g.open[self] = time.monotonic()
        if len(g.open) > g.max_connections:
            idle = next((c for c in g.open if c is not self and not c.busy), None)
            (idle or self).transport.close()  # all busy: the newcomer goes
            g.evicted += 1
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self.guard.open.pop(self, None)
        self._disarm()
        super().connection_lost(exc)

    @property
    def busy(self) -> bool:
        """A request is in progress (its headers came; its response is not done)."""
        return self.cycle is not None and not self.cycle.response_complete

    def _arm(self) -> None:
        self._disarm()
        self._header_timer = self.loop.call_later(self.guard.header_timeout, self._header_late)

    def _disarm(self) -> None:
        t = getattr(self, "_header_timer", None)
        if t is not None:
            t.cancel()
            self._header_timer = None

    def _header_late(self) -> None:
        if not self.busy and not self.transport.is_closing():
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        if self.lingering:  # a refused request's rest: read and dropped
            return
        super().data_received(data)
        if self.busy:
            self._disarm()
            self.guard.open.move_to_end(self)

    def send_400_response(self, msg: str) -> None:
        """A request h11 cannot read, refused as every other: 431 for headers past the
        limit, 400 otherwise, the JSON error shape, and the connection closed."""
        status = getattr(self.broken, "error_status_hint", 400) if self.broken else 400
        if status == 431:
            why = f"the request's headers are larger than the limit of {self.conn._max_incomplete_event_size} bytes"
        else:
            why = f"a malformed HTTP request: {self.broken or msg}"
        body = json.dumps({"detail": [{"loc": ["header"], "msg": why, "type": "bad_request"}]}).encode()
        headers = [(b"content-type", b"application/json"), (b"connection", b"close"),
                   (b"content-length", str(len(body)).encode())]
        try:
            self.transport.write(self.conn.send(h11.Response(status_code=status, headers=headers)))
            self.transport.write(self.conn.send(h11.Data(data=body)))
            self.transport.write(self.conn.send(h11.EndOfMessage()))
        except h11.LocalProtocolError:  # h11 is past answering (a response had begun)
            pass
        self._linger()

    def _linger(self) -> None:
        """Close after the refusal as nginx's lingering close does: our side shut, what the
        client still sends read and dropped for up to `linger` seconds, then closed. Closed
        at once, the kernel answers the client's unread bytes with a reset, which can reach
        it before the refusal (a client still sending a 1 MB header saw a broken pipe, not
        the 431)."""
        if self.transport.is_closing():
            return
        self.lingering = True
        if self.transport.can_write_eof():
            self.transport.write_eof()
        asyncio.get_running_loop().call_later(self.guard.linger, self.transport.close)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm()  # the next request's headers have their own deadline
