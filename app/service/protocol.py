"""The connection-level time limits of the service (``docs/service.md``, "Limits and
timeouts"): uvicorn's h11 protocol with a deadline for the request headers, a minimum rate for
the body, and a lingering close after an answer given before the body was read.
:func:`guarded_protocol` makes the class passed as ``uvicorn.run(http=...)``."""

from __future__ import annotations

import asyncio
from typing import Any, ClassVar, Final

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .settings import ConnectionLimits

_TIMEOUT_BODY: Final = b"the request did not arrive in time\n"
_TIMEOUT_RESPONSE: Final = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\n"
    b"connection: close\r\ncontent-length: %d\r\n\r\n%s" % (len(_TIMEOUT_BODY), _TIMEOUT_BODY)
)
_MIN_CHECK_S: Final = 0.1
"""The body-rate check runs at most this often on one connection."""


class _LingeringTransport:
    """The connection's transport as uvicorn's protocol sees it: :meth:`close` while the
    request body is still arriving half-closes instead (the answer is sent, then FIN) and
    lets :class:`GuardedH11Protocol` drop what still arrives, for a bounded time, before
    the socket is closed. Closing a socket with unread data makes the kernel reset the
    connection, which can destroy the answer before the client reads it."""

    def __init__(self, transport: asyncio.Transport, protocol: GuardedH11Protocol) -> None:
        self._transport = transport
        self._protocol = protocol

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)

    def close(self) -> None:
        if self._protocol.lingering or self._transport.is_closing():
            return
        if self._protocol.body_unread() and self._transport.can_write_eof():
            self._protocol.start_lingering()
        else:
            self._transport.close()

    def is_closing(self) -> bool:
        return self._protocol.lingering or self._transport.is_closing()


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with the deadlines of :class:`ConnectionLimits` on each
    connection: headers within ``header_timeout_s``, the body at ``body_min_bytes_per_s``
    after ``body_grace_s``, and a lingering close after an early answer.

    The deadlines live here, at the connection, and not around the application's ASGI
    ``receive``: a client that never completes its headers never reaches the application,
    and a body the application does not read (an early 413) must be timed all the same.
    The time the server itself stops reading (uvicorn's flow control while the application
    is busy) is not counted against the client. ``limits`` is set on a subclass by
    :func:`guarded_protocol`."""

    limits: ClassVar[ConnectionLimits] = ConnectionLimits()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lingering = False
        self._header_timer: asyncio.TimerHandle | None = None
        self._body_timer: asyncio.TimerHandle | None = None
        self._linger_timer: asyncio.TimerHandle | None = None
        self._body_start = 0.0
        self._body_bytes = 0
        self._body_paused_s = 0.0
        self._body_checked = 0.0
        self._dropped = 0

    # -- uvicorn's hooks ---------------------------------------------------------------------

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self.transport = _LingeringTransport(transport, self)  # type: ignore[assignment]
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timers()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self.lingering:  # the answer is out: drop the rest of the body
            self._dropped += len(data)
            if self._dropped > self.limits.linger_bytes:
                self._close_now()
            return
        if self._body_timer is not None:
            self._body_bytes += len(data)
        super().data_received(data)

    def handle_events(self) -> None:
        super().handle_events()
        self._follow_request_state()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._follow_request_state()

    # -- the deadlines -------------------------------------------------------------------------

    def body_unread(self) -> bool:
        """Whether the client may still be sending the current request's body."""
        return self.conn.their_state is h11.SEND_BODY

    def start_lingering(self) -> None:
        self.lingering = True
        self._cancel_timers()
        self.flow.resume_reading()
        raw = self._raw_transport()
        raw.write_eof()
        self._linger_timer = self.loop.call_later(self.limits.linger_s, self._close_now)

    def _raw_transport(self) -> asyncio.Transport:
        t = self.transport
        return t._transport if isinstance(t, _LingeringTransport) else t

    def _close_now(self) -> None:
        self._cancel_timers()
        raw = self._raw_transport()
        if not raw.is_closing():
            raw.close()

    def _cancel_timers(self) -> None:
        for name in ("_header_timer", "_body_timer", "_linger_timer"):
            timer = getattr(self, name)
            if timer is not None:
                timer.cancel()
                setattr(self, name, None)

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(
                self.limits.header_timeout_s, self._timed_out, "headers"
            )

    def _follow_request_state(self) -> None:
        """Arm or cancel the deadlines after h11 has moved: waiting for a request (headers
        deadline), receiving a body (rate deadline), or neither."""
        state = self.conn.their_state
        if state is h11.IDLE:
            self._arm_header_timer()
            return
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        if state is h11.SEND_BODY:
            if self._body_timer is None:
                now = self.loop.time()
                self._body_start = self._body_checked = now
                self._body_bytes, self._body_paused_s = 0, 0.0
                self._body_timer = self.loop.call_later(self._body_wait(), self._check_body)
        elif self._body_timer is not None:
            self._body_timer.cancel()
            self._body_timer = None

    def _body_wait(self) -> float:
        """Seconds until the body received so far falls below the minimum rate."""
        lim = self.limits
        due = (
            self._body_start
            + self._body_paused_s
            + lim.body_grace_s
            + self._body_bytes / lim.body_min_bytes_per_s
        )
        return max(due - self.loop.time(), _MIN_CHECK_S)

    def _check_body(self) -> None:
        self._body_timer = None
        if self.conn.their_state is not h11.SEND_BODY or self.lingering:
            return
        now = self.loop.time()
        if self.flow.read_paused:  # the server is not reading: not the client's time
            self._body_paused_s += now - self._body_checked
        self._body_checked = now
        lim = self.limits
        allowed = now - self._body_start - self._body_paused_s - lim.body_grace_s
        if self.flow.read_paused or self._body_bytes >= allowed * lim.body_min_bytes_per_s:
            self._body_timer = self.loop.call_later(self._body_wait(), self._check_body)
            return
        self._timed_out("body")

    def _timed_out(self, phase: str) -> None:
        """Answer 408 where an answer can still be sent, then close the connection."""
        if phase == "headers":
            self._header_timer = None
        raw = self._raw_transport()
        if raw.is_closing() or self.lingering:
            return
        cycle = self.cycle
        if phase == "headers":
            can_answer = self.conn.their_state is h11.IDLE and self.conn.our_state is h11.IDLE
        else:
            can_answer = cycle is not None and not cycle.response_started
        if can_answer:
            if cycle is not None and not cycle.response_complete:
                cycle.response_started = True
            raw.write(_TIMEOUT_RESPONSE)
        if cycle is not None and not cycle.response_complete:
            cycle.disconnected = True  # the application's next receive() is a disconnect
            cycle.message_event.set()
        self.logger.info(
            "%s: closed a connection whose request %s did not arrive in time",
            f"{self.client[0]}:{self.client[1]}" if self.client else "client",
            "headers" if phase == "headers" else "body",
        )
        self._close_now()


def guarded_protocol(limits: ConnectionLimits) -> type[GuardedH11Protocol]:
    """A :class:`GuardedH11Protocol` with ``limits``, for ``uvicorn.run(http=...)``."""
    return type("GuardedH11Protocol", (GuardedH11Protocol,), {"limits": limits})
