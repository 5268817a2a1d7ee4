"""The HTTP port's defences against slow and piled-up clients, on uvicorn's own HTTP/1.1 protocol.

uvicorn (h11) keeps a connection as long as its client keeps it: a client that sends its request
line and headers a byte at a time (slowloris), or opens connections and sends nothing, holds a file
descriptor and a protocol object forever, and thousands of them exhaust the process's descriptors
(EMFILE: then nobody is served). :class:`GuardedH11Protocol` is uvicorn's ``H11Protocol`` (passed as
``uvicorn.Config(http=...)``, its documented hook for the protocol class) with two bounds:

- a **header-read deadline**: a request's line and headers must arrive within ``header_timeout_s``
  of its first byte (of the connection's opening for the first request); otherwise the connection
  is closed. The wait for the next request on a kept-alive connection is uvicorn's own
  ``timeout_keep_alive``, and h11's ``max_incomplete_event_size`` bounds the headers' size;
- a **connection cap**: beyond ``max_connections`` open connections a new one is closed at once
  (its descriptor freed), so the descriptors held by clients stay bounded whatever they do.

Everything these bounds and uvicorn's own guards log (refused connections, invalid requests,
the concurrency limit's 503s) and the event loop's accept errors (EMFILE) go out at most once per
interval per kind of line (:class:`ThrottleFilter`, :func:`throttled_exception_handler`).
:func:`uvicorn_options` gathers them for ``uvicorn.Config``; ``vprloc serve`` sets them from
:class:`service.config.Settings` (``http_*``).
"""
from __future__ import annotations

import asyncio
import logging
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from ..logs import Throttle

log = logging.getLogger("vprloc.http")


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header-read deadline and a cap on open connections."""

    #: set by :func:`guarded_protocol` (a subclass per server)
    header_timeout_s: float = 10.0
    max_connections: int = 1024
    throttle: Throttle = Throttle(10.0)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        if len(self.connections) >= self.max_connections:
            self.throttle.log(log, logging.WARNING, "cap", "HTTP: %d connections open, the maximum: closing new "
                              "ones at once", len(self.connections))
            self.transport = transport
            transport.abort()
            return
        super().connection_made(transport)
        self._arm()

    def _arm(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_late)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_late(self) -> None:
        self._header_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            self.throttle.log(log, logging.INFO, "late", "HTTP: a request's headers did not arrive within %g s: "
                              "connection closed", self.header_timeout_s)
            self.transport.abort()

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:
            self._arm()  # a new request begins (the first one's deadline runs from the connection's opening)
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:
            self._disarm()  # its line and headers are in

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        if self not in self.connections:  # refused by the cap: uvicorn never counted it
            return
        super().connection_lost(exc)


def guarded_protocol(header_timeout_s: float, max_connections: int) -> type[GuardedH11Protocol]:
    """A :class:`GuardedH11Protocol` class with these bounds (one per server: they are class fields)."""
    return type("GuardedH11Protocol", (GuardedH11Protocol,),
                {"header_timeout_s": float(header_timeout_s), "max_connections": int(max_connections),
                 "throttle": Throttle(10.0)})


class ThrottleFilter(logging.Filter):
    """A logging filter letting each distinct message through at most once per interval."""

    def __init__(self, interval_s: float = 10.0) -> None:
        super().__init__()
        self.throttle = Throttle(interval_s)

    def filter(self, record: logging.LogRecord) -> bool:
        return self.throttle.allow(f"{record.name}:{record.msg}") is not None


def throttled_exception_handler(interval_s: float = 10.0):
    """An event-loop exception handler that reports each kind of error (its message, e.g. "socket.accept()
    out of system resource" on EMFILE) at most once per interval, through the loop's default handler."""
    throttle = Throttle(interval_s)

    def handler(loop: asyncio.AbstractEventLoop, context: dict) -> None:
        exc = context.get("exception")
        kind = f"{context.get('message')}:{type(exc).__name__ if exc else ''}"
        held = throttle.allow(kind)
        if held is None:
            return
        if held:
            context = {**context, "message": f"{context.get('message')} ({held} more since the last such line)"}
        loop.default_exception_handler(context)

    return handler


def uvicorn_options(settings: Any) -> dict[str, Any]:
    """``uvicorn.Config`` keyword arguments of the HTTP bounds in ``settings``."""
    return {
        "http": guarded_protocol(settings.http_header_timeout_s, settings.http_max_connections),
        # uvicorn answers 503 once connections or requests in flight reach this: the cap above closes
        # connections first, so only requests in flight reach it
        "limit_concurrency": settings.http_max_connections + 1,
        "timeout_keep_alive": settings.http_keep_alive_s,
        "h11_max_incomplete_event_size": settings.http_max_header_bytes,
        "backlog": 1024,
    }


def install_log_throttles() -> None:
    """Throttle uvicorn's per-request warnings (invalid requests, the concurrency limit's 503s)."""
    for name in ("uvicorn.error",):
        logger = logging.getLogger(name)
        if not any(isinstance(f, ThrottleFilter) for f in logger.filters):
            logger.addFilter(ThrottleFilter(10.0))
