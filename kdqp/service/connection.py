"""Connection limits of the planning service, and the uvicorn server that applies them.

``kdqp serve`` calls :func:`run`. uvicorn's own options cover part of the limits:

* ``timeout_keep_alive``: an idle keep-alive connection is closed (``keepalive_s``);
* ``backlog``: the listen queue;
* ``h11_max_incomplete_event_size``: a backstop of the header size limit (400).

The rest is here, in a subclass of uvicorn's h11 protocol (:class:`GuardedH11Protocol`)
and a small ASGI guard (:class:`RequestGuard`):

====================  ======================================================  ======
limit                 what happens beyond it                                  status
====================  ======================================================  ======
``max_header_bytes``  request line + headers larger: answered, closed          431
``header_timeout_s``  headers not complete in time after the connection (or    408
                      after the first byte of a keep-alive request): closed
                      (an idle new connection is closed silently)
``body_timeout_s``    body not complete after this much reading time (not      408
                      counted while the application has not consumed what
                      came): closed
``max_connections``   a new connection beyond the open ones: answered, closed  503
                      (capped below the process's file-descriptor limit, whose
                      soft value is raised to the hard one when needed)
``max_headers``       more header lines                                       431
``max_concurrency``   more requests being answered at once (``/v1/health``     503
                      not counted), with ``Retry-After``
====================  ======================================================  ======

Every answer is the service's error body ``{"error": {"type", "message", "field"}}``.
A connection-level answer is written straight to the socket (the request never reached
the application) and the connection is closed. The memory a connection can hold before
its request reaches the application is thus at most ``max_header_bytes`` plus one read
(256 kB), for at most ``header_timeout_s``.
"""

from __future__ import annotations

import asyncio
import gc
import importlib
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import h11
import uvicorn
from uvicorn.protocols.http.flow_control import FlowControl
from uvicorn.protocols.http.h11_impl import H11Protocol

if TYPE_CHECKING:
    from starlette.types import ASGIApp, Receive, Scope, Send

log = logging.getLogger("kdqp.service.connection")

#: File descriptors kept free beside the connections (workers, logs, temporary files).
FD_RESERVE = 64

#: Extra bytes h11 may buffer beyond ``max_header_bytes`` before its own 400 (backstop:
#: the 431 of :class:`GuardedH11Protocol` comes first, after at most one read).
H11_SLACK_BYTES = 1024 * 1024

#: How long a refused connection is kept, its answer sent and its writing side shut,
#: reading (and dropping) what the client still sends, so that the client reads the
#: answer instead of a reset [s].
LINGER_S = 0.5
#: Most bytes read (and dropped) from a lingering connection; then reading pauses.
LINGER_BYTES = 1024 * 1024

#: Paths not counted by the concurrency limit (cheap, and what monitoring polls).
EXEMPT_PATHS = frozenset({"/v1/health"})

_REASONS = {408: b"Request Timeout", 431: b"Request Header Fields Too Large",
            503: b"Service Unavailable"}


@dataclass(frozen=True)
class ConnectionLimits:
    """Limits of one connection (see the module table).

    Attributes:
        max_header_bytes: Largest request line + headers [bytes].
        header_timeout_s: Time to receive the headers [s].
        body_timeout_s: Time to receive the body after the headers [s].
        max_connections: Open connections (already capped below the fd limit).
        retry_after_s: ``Retry-After`` of the 503 answer [s].
    """

    max_header_bytes: int
    header_timeout_s: float
    body_timeout_s: float
    max_connections: int
    retry_after_s: int


def error_body(kind: str, message: str, field: str | None = None) -> bytes:
    """The service's error body ``{"error": {"type", "message", "field"}}`` as JSON."""
    return json.dumps({"error": {"type": kind, "message": message, "field": field}}).encode()


def raw_answer(status: int, kind: str, message: str, *,
               retry_after: int | None = None) -> bytes:
    """A whole HTTP/1.1 error answer with ``Connection: close``, as bytes for the socket."""
    body = error_body(kind, message)
    head = [b"HTTP/1.1 %d %s" % (status, _REASONS[status]),
            b"content-type: application/json", b"content-length: %d" % len(body),
            b"connection: close"]
    if retry_after is not None:
        head.append(b"retry-after: %d" % retry_after)
    return b"\r\n".join(head) + b"\r\n\r\n" + body


def raise_fd_limit(wanted: int) -> int:
    """Raise the soft ``RLIMIT_NOFILE`` towards ``wanted`` (at most the hard limit).

    Returns:
        The soft limit in force afterwards (``wanted`` when unlimited or unknown).
    """
    try:
        import resource
    except ImportError:  # not POSIX: nothing to raise
        return wanted
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return wanted
    target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
    if soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            log.warning("could not raise the file-descriptor limit from %d to %d", soft, target)
    return int(soft)


def connection_cap(max_connections: int, reserve: int = FD_RESERVE) -> int:
    """``max_connections``, capped ``reserve`` descriptors below the (raised) fd limit."""
    soft = raise_fd_limit(max_connections + reserve)
    cap = max(1, min(max_connections, soft - reserve))
    if cap < max_connections:
        log.warning("max_connections %d capped to %d (file-descriptor limit %d)",
                    max_connections, cap, soft)
    return cap


class BodyClock:
    """Time left to receive a request body, counted only while the server reads it (not
    while uvicorn's flow control has paused reading because the application has not
    consumed what came), so a slow application never times a client out.

    Args:
        loop: The event loop.
        budget: Reading time allowed for one body [s].
        expired: Called when it is used up.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, budget: float,
                 expired: Callable[[], None]) -> None:
        self.loop, self.budget, self.expired = loop, budget, expired
        self.left: float | None = None  # None: no body being read
        self._since = 0.0
        self._timer: asyncio.TimerHandle | None = None

    def start(self, paused: bool) -> None:
        """A body begins (no-op if one is being timed)."""
        if self.left is None:
            self.left = self.budget
            if not paused:
                self.resume()

    def pause(self) -> None:
        """Reading paused: stop counting."""
        if self._timer is not None and self.left is not None:
            self._timer.cancel()
            self._timer = None
            self.left -= self.loop.time() - self._since

    def resume(self) -> None:
        """Reading resumed: count again."""
        if self.left is not None and self._timer is None:
            self._since = self.loop.time()
            self._timer = self.loop.call_later(max(0.0, self.left), self._expire)

    def stop(self) -> None:
        """The body is complete (or the connection gone)."""
        self._timer = _cancel(self._timer)
        self.left = None

    def _expire(self) -> None:
        self._timer = None
        self.left = None
        self.expired()


class ClockedFlow(FlowControl):
    """uvicorn's flow control, pausing and resuming a :class:`BodyClock` with reading."""

    def __init__(self, transport: asyncio.Transport, clock: BodyClock) -> None:
        super().__init__(transport)
        self.clock = clock

    def pause_reading(self) -> None:
        """Pause reading and the clock."""
        super().pause_reading()
        self.clock.pause()

    def resume_reading(self) -> None:
        """Resume reading and the clock."""
        super().resume_reading()
        self.clock.resume()


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with header and body read timeouts, a header size limit and
    a connection cap (values in the class attribute :attr:`limits`; see
    :func:`protocol_class`)."""

    limits: ClassVar[ConnectionLimits]
    refused: ClassVar[int] = 0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._refused = False
        self._lingering = False
        self._header_timer: asyncio.TimerHandle | None = None
        self._body = BodyClock(self.loop, self.limits.body_timeout_s, self._body_timeout)
        self._pending = 0  # bytes of headers received and not yet parsed into a request
        self._drop_left = 0  # bytes a lingering connection may still read and drop

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        """Refuse a connection beyond the cap (503), else serve it with a header timer."""
        if len(self.connections) >= self.limits.max_connections:
            self._refuse(transport)
            return
        super().connection_made(transport)
        self.flow = ClockedFlow(transport, self._body)
        self._header_timer = self.loop.call_later(self.limits.header_timeout_s,
                                                  self._header_timeout)

    def _refuse(self, transport: asyncio.Transport) -> None:
        self._refused = True
        self.transport = transport
        cls = type(self)
        cls.refused += 1
        if cls.refused == 1 or cls.refused % 1000 == 0:
            log.warning("connection cap %d reached: %d connections refused so far",
                        self.limits.max_connections, cls.refused)
        self._linger(raw_answer(503, "Overloaded", "too many open connections",
                                retry_after=self.limits.retry_after_s))

    def _linger(self, answer: bytes | None) -> None:
        """Send ``answer``, shut the writing side, drop further input, close soon."""
        self._lingering = True
        self._drop_left = LINGER_BYTES
        if answer is not None:
            self.transport.write(answer)
        if self.transport.can_write_eof():
            self.transport.write_eof()
        self.loop.call_later(LINGER_S, self.transport.close)

    def data_received(self, data: bytes) -> None:
        """Feed h11, then check the header size and (re)arm or stop the timers."""
        if self._lingering:
            self._drop_left -= len(data)
            if self._drop_left < 0:
                self.transport.pause_reading()
            return
        super().data_received(data)
        if self.transport.is_closing():
            return
        if self.transport.get_protocol() is not self:  # upgraded (a WebSocket): not HTTP now
            self._header_timer = _cancel(self._header_timer)
            self._body.stop()
            return
        if self.conn.their_state is h11.IDLE:
            self._pending += len(data)
            if self._pending > self.limits.max_header_bytes:
                self._answer_and_close(431, "HeadersTooLarge", "request headers larger than "
                                       f"max_header_bytes ({self.limits.max_header_bytes})")
            elif self._header_timer is None:
                self._header_timer = self.loop.call_later(self.limits.header_timeout_s,
                                                          self._header_timeout)
            return
        self._pending = 0
        self._header_timer = _cancel(self._header_timer)
        if self.conn.their_state is h11.SEND_BODY:
            self._body.start(paused=self.flow.read_paused)
        else:
            self._body.stop()

    def connection_lost(self, exc: Exception | None) -> None:
        """Stop the timers, then let uvicorn clean up."""
        self._header_timer = _cancel(self._header_timer)
        self._body.stop()
        if not self._refused:
            super().connection_lost(exc)

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
            return
        if self._pending == 0:
            self.transport.close()  # idle: nothing was asked
            return
        log.info("request headers not received within %g s: connection closed",
                 self.limits.header_timeout_s)
        self._answer_and_close(408, "RequestTimeout", "request headers not received within "
                               f"header_timeout_s ({self.limits.header_timeout_s:g} s)")

    def _body_timeout(self) -> None:
        if self.transport.is_closing() or self.conn.their_state is not h11.SEND_BODY:
            return
        log.info("request body not received within %g s: connection closed",
                 self.limits.body_timeout_s)
        self._answer_and_close(408, "RequestTimeout", "request body not received within "
                               f"body_timeout_s ({self.limits.body_timeout_s:g} s)")

    def _answer_and_close(self, status: int, kind: str, message: str) -> None:
        """Answer ``status`` unless a response already started, and close the connection
        (after :data:`LINGER_S`).

        The application's cycle (if any) is told the client left: its reads return
        ``http.disconnect`` and its writes are dropped.
        """
        cycle = self.cycle
        started = cycle is not None and cycle.response_started
        if cycle is not None:
            cycle.disconnected = True
            cycle.message_event.set()
        self._header_timer = _cancel(self._header_timer)
        self._body.stop()
        if started:
            self.transport.close()
        else:
            self._linger(raw_answer(status, kind, message))


def _cancel(timer: asyncio.TimerHandle | None) -> asyncio.TimerHandle | None:
    """Cancel ``timer`` if set; ``None`` (what the timer's attribute becomes)."""
    if timer is not None:
        timer.cancel()
    return None


def protocol_class(limits: ConnectionLimits) -> type[GuardedH11Protocol]:
    """A :class:`GuardedH11Protocol` subclass bound to ``limits`` (uvicorn's ``http=``)."""
    return type("KdqpH11Protocol", (GuardedH11Protocol,), {"limits": limits, "refused": 0})


class RequestGuard:
    """ASGI guard: the header count (431) and the concurrency limit (503).

    Args:
        app: The application.
        max_headers: Most header lines of a request.
        max_concurrency: Most requests answered at once (paths in :data:`EXEMPT_PATHS`
            not counted).
        retry_after_s: ``Retry-After`` of the 503 answer [s].
    """

    def __init__(self, app: ASGIApp, *, max_headers: int, max_concurrency: int,
                 retry_after_s: int) -> None:
        self.app = app
        self.max_headers = max_headers
        self.max_concurrency = max_concurrency
        self.retry_after_s = retry_after_s
        self.active = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """ASGI entry point."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if len(scope["headers"]) > self.max_headers:
            await _send_error(send, 431, "HeadersTooLarge",
                              f"more than max_headers ({self.max_headers}) request headers")
            return
        if scope["path"] in EXEMPT_PATHS:
            await self.app(scope, receive, send)
            return
        if self.active >= self.max_concurrency:
            await _send_error(send, 503, "Overloaded", "too many requests being answered; "
                              "retry later", retry_after=self.retry_after_s)
            return
        self.active += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.active -= 1


async def _send_error(send: Send, status: int, kind: str, message: str, *,
                      retry_after: int | None = None) -> None:
    body = error_body(kind, message)
    headers = [(b"content-type", b"application/json"),
               (b"content-length", str(len(body)).encode()), (b"connection", b"close")]
    if retry_after is not None:
        headers.append((b"retry-after", str(retry_after).encode()))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def build_config(app: ASGIApp, settings: Any) -> uvicorn.Config:
    """The uvicorn configuration serving ``app`` with the connection limits of ``settings``.

    Args:
        app: The ASGI application (``create_app(settings)``).
        settings: The service settings (``host``, ``port``, ``log_level`` and the
            connection limits ``max_header_bytes``, ``max_headers``, ``header_timeout_s``,
            ``body_timeout_s``, ``keepalive_s``, ``max_connections``, ``max_concurrency``,
            ``retry_after_s``).
    """
    cap = connection_cap(settings.max_connections)
    limits = ConnectionLimits(max_header_bytes=settings.max_header_bytes,
                              header_timeout_s=settings.header_timeout_s,
                              body_timeout_s=settings.body_timeout_s, max_connections=cap,
                              retry_after_s=settings.retry_after_s)
    guarded = RequestGuard(app, max_headers=settings.max_headers,
                           max_concurrency=settings.max_concurrency,
                           retry_after_s=settings.retry_after_s)
    return uvicorn.Config(
        guarded, host=settings.host, port=settings.port, log_level=settings.log_level,
        # the service logs one line per request itself (with its request id)
        access_log=False, http=protocol_class(limits),
        h11_max_incomplete_event_size=settings.max_header_bytes + H11_SLACK_BYTES,
        timeout_keep_alive=settings.keepalive_s, backlog=2048,
        # uvicorn's own cap (a plain-text 503) stays above ours, as a backstop
        limit_concurrency=cap + 1, timeout_graceful_shutdown=5)


def run(settings: Any) -> None:
    """Serve the planning service on ``settings.host:settings.port`` until stopped.

    Args:
        settings: The service settings (:class:`Settings` of the service package).
    """
    try:
        create_app = importlib.import_module("kdqp.service.app").create_app
    except ImportError:  # before the service package moved
        create_app = importlib.import_module("server.app").create_app
    config = build_config(create_app(settings), settings)
    freeze_heap()
    uvicorn.Server(config).run()


def freeze_heap() -> None:
    """Collect, then take every object alive (the imported modules, the app) out of the
    garbage collector's generations (:func:`gc.freeze`), before serving: a later collection
    walks only what the service made since, so its pause, a tail of ``/v1/control`` ticks,
    stays short (a generation-1 collection in a control session: 1.4 ms before, ≈ 0.1 ms
    after, measured with ``examples/bench_control_ws.py``)."""
    gc.collect()
    gc.freeze()
