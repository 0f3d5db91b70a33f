"""uvicorn's HTTP/1.1 protocol with the read timeouts it lacks: slow clients cannot hold connections.

uvicorn bounds the idle time between requests (``timeout_keep_alive``) but not the time a client takes to
send a request: a connection that sends a request line and then one header byte every few seconds, or
announces a large body and trickles it, stays open forever. :func:`guarded_protocol` subclasses uvicorn's
own protocol class (httptools when installed, else h11) and adds, per connection:

* **head timeout**: the request line and headers must be complete ``header_timeout_s`` after the
  connection opened (first request) or after the first byte of the next request (keep-alive). The timer
  runs only while no request is being served, so a slow model never closes a connection;
* **body minimum rate**: once the headers are in, the body must average ``body_min_rate`` bytes/s after
  ``body_grace_s``: at ``t`` seconds after the headers, at least ``body_min_rate * t`` bytes must have
  arrived. Time during which uvicorn paused reading (the application is not consuming the body) does not
  count against the client.

A connection that misses either gets ``408 Request Timeout`` (``Connection: close``) when no response has
started, and is closed; the application sees the client disconnect. The connection cap is uvicorn's own
``limit_concurrency`` (see :func:`uvicorn_limits`): a request on a connection beyond it gets 503.

Every check is a single ``loop.call_later`` timer per connection, set to the moment the client would
become too slow (no polling), so thousands of slow connections cost next to nothing.
"""

from __future__ import annotations

import asyncio
import logging
import time

log = logging.getLogger(__name__)

_HEAD, _BODY, _SERVING = "head", "body", "serving"
REQUEST_TIMEOUT_RESPONSE = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\ncontent-length: 16\r\n"
    b"connection: close\r\n\r\nrequest timeout\n"
)


def _base_protocol() -> type[asyncio.Protocol]:
    """uvicorn's httptools protocol when httptools is installed, else its h11 one (what ``http="auto"``
    picks, never a third-party implementation)."""
    try:
        import httptools  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the installed extras
        from uvicorn.protocols.http.h11_impl import H11Protocol

        return H11Protocol
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    return HttpToolsProtocol


class _SlowClientGuard:
    """Mixin over a uvicorn HTTP/1.1 protocol (``HttpToolsProtocol`` or ``H11Protocol``); it relies on
    their shared state only: ``transport``, ``flow`` (read pausing), ``loop`` and ``cycle`` (the current
    request: a new object once a request's headers are parsed, ``more_body`` False once its body is
    complete, ``response_started`` / ``response_complete``)."""

    header_timeout_s: float = 10.0
    body_min_rate: float = 1024.0
    body_grace_s: float = 10.0

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._phase = _HEAD
        self._timer: asyncio.TimerHandle | None = None
        self._seen_cycle = None
        self._body_start = 0.0  # monotonic time the body phase began, moved on by paused reading
        self._body_bytes = 0
        self._checked_at = 0.0

    # ------------------------------------------------------------------------------------ protocol hooks
    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._arm(self.header_timeout_s, self._head_timeout)

    def data_received(self, data: bytes) -> None:
        if self._phase == _HEAD and self._timer is None and self._idle():
            self._arm(self.header_timeout_s, self._head_timeout)  # first byte of the next request
        elif self._phase == _BODY:
            self._body_bytes += len(data)
        super().data_received(data)
        self._follow()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._follow()  # a pipelined request may have started

    def connection_lost(self, exc) -> None:
        self._cancel()
        super().connection_lost(exc)

    # --------------------------------------------------------------------------------------- the phases
    def _idle(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _follow(self) -> None:
        """Move the phase on from what the parser did: new headers -> body (or serving) -> serving."""
        cycle = self.cycle
        if cycle is not None and cycle is not self._seen_cycle:  # a request's headers are complete
            self._seen_cycle = cycle
            self._cancel()
            if cycle.more_body and self.body_min_rate > 0:
                self._phase = _BODY
                self._body_start = self._checked_at = time.monotonic()
                self._body_bytes = 0
                self._arm(self.body_grace_s, self._body_check)
            else:
                self._phase = _SERVING
        if self._phase == _BODY and cycle is not None and not cycle.more_body:
            self._cancel()
            self._phase = _SERVING
        if self._phase == _SERVING and self._idle():
            self._phase = _HEAD  # answered: uvicorn's keep-alive timer runs until the next request's first byte

    def _arm(self, delay: float, callback) -> None:
        self._cancel()
        self._timer = self.loop.call_later(max(0.0, delay), callback)

    def _cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _head_timeout(self) -> None:
        self._timer = None
        if self._phase == _HEAD and self._idle():
            self._close_slow(f"request headers not complete within {self.header_timeout_s:g} s")

    def _body_check(self) -> None:
        self._timer = None
        if self._phase != _BODY:
            return
        now = time.monotonic()
        if self.flow is not None and self.flow.read_paused:  # the server is not reading: not the client's fault
            self._body_start += now - self._checked_at
            self._checked_at = now
            self._arm(1.0, self._body_check)
            return
        self._checked_at = now
        elapsed = now - self._body_start
        if elapsed >= self.body_grace_s and self._body_bytes < self.body_min_rate * elapsed:
            self._close_slow(
                f"request body slower than {self.body_min_rate:g} bytes/s "
                f"({self._body_bytes} bytes in {elapsed:.1f} s)"
            )
            return
        # the next moment the client would fall below the rate with no more bytes
        due = max(self.body_grace_s, self._body_bytes / self.body_min_rate)
        self._arm(due - elapsed + 0.05, self._body_check)

    def _close_slow(self, why: str) -> None:
        transport = self.transport
        if transport is None or transport.is_closing():
            return
        log.info("closing a slow HTTP connection from %s: %s", _peer(self.client), why)
        cycle = self.cycle
        if cycle is None or cycle.response_complete or not cycle.response_started:  # no response half-written
            transport.write(REQUEST_TIMEOUT_RESPONSE)
        transport.close()


def _peer(client) -> str:
    return f"{client[0]}:{client[1]}" if client else "?"


def guarded_protocol(*, header_timeout_s: float, body_min_rate: float, body_grace_s: float,
                     base: type[asyncio.Protocol] | None = None) -> type[asyncio.Protocol]:
    """uvicorn's HTTP protocol class (``base``: default httptools, else h11) with these read timeouts;
    pass it as ``uvicorn.Config(http=...)``."""
    base = base or _base_protocol()
    return type(
        f"SlowClientGuard{base.__name__}", (_SlowClientGuard, base),
        {"header_timeout_s": header_timeout_s, "body_min_rate": body_min_rate, "body_grace_s": body_grace_s},
    )


def uvicorn_limits(config) -> dict:
    """The ``uvicorn.Config`` keyword arguments of the slow-client settings of a ServiceConfig.

    ``limit_concurrency`` counts the open connections including the one asking (and the running request
    tasks), so ``http_max_connections + 1`` serves exactly ``http_max_connections`` connections; a request
    on any further one gets uvicorn's 503 with ``Connection: close``."""
    return {
        "http": guarded_protocol(
            header_timeout_s=config.http_header_timeout_s, body_min_rate=config.http_body_min_rate,
            body_grace_s=config.http_body_grace_s,
        ),
        "limit_concurrency": config.http_max_connections + 1,
    }
