"""Serving with connection hygiene: every service's uvicorn, hardened the same way.

What a client on the same network must not be able to do is hold the server's capacity with
connections that send nothing, or half a request. uvicorn alone times out only an idle
keep-alive connection *after* a response, and its `limit_concurrency` counts sockets, so 256
idle sockets refuse everyone. Here:

- `header_timeout_s`: a connection gets this long, from its opening or from the first byte of
  a request, to complete the request's headers; `body_timeout_s`, from the end of the headers
  to the end of the body. Past either it is answered 408 and closed.
- `keep_alive_s`: an idle connection between requests is closed after this (uvicorn's own
  keep-alive timeout).
- `max_connections`: above it, each new connection closes the longest-idle one (idle: no
  request in the application; a half-sent request counts as idle since its first byte), so a
  client that sends a complete request promptly is never refused for lack of sockets.
- `max_concurrency`: requests inside the application at once, counted by `RequestLimit`;
  one more is answered 503 with `Retry-After` at once.

`serve(app, host=..., port=..., connections=...)` runs uvicorn with `GuardedHttpProtocol`
(uvicorn's httptools protocol plus the timers above) and `RequestLimit` around the app.
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Callable
from typing import Any, cast

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from .asgi import RECEIVED_AT, Scope, send_json
from .connections import ConnectionSettings

__all__ = ["ConnectionSettings", "GuardedHttpProtocol", "RequestLimit", "guarded", "serve",
           "uvicorn_options"]

_TIMEOUT_408 = (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\n"
                b"content-length: 24\r\nconnection: close\r\n\r\nrequest was not complete")


class GuardedHttpProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with header and body read timeouts and idle eviction at
    the connection cap (see the module docstring), which stamps each request's scope with
    when it began reading it (`asgi.RECEIVED_AT`: a fast path's deadline counts from there,
    not from when the event loop got round to the app). `connections` is bound by
    `serve`."""

    def __init__(self, *args: Any, connections: ConnectionSettings, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._limits = connections
        self._read_timer: Any = None
        self._idle_since: float | None = None  # None while a request is in the application

    # -- connection life ------------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._idle_since = time.monotonic()
        self._arm(self._limits.header_timeout_s)
        if len(self.connections) > self._limits.max_connections:
            self._evict_longest_idle()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _evict_longest_idle(self) -> None:
        idle = [c for c in self.connections if isinstance(c, GuardedHttpProtocol)
                and c is not self and c._idle_since is not None]
        if idle:
            min(idle, key=lambda c: cast(float, c._idle_since)).close_idle()

    def close_idle(self) -> None:
        self._disarm()
        if not self.transport.is_closing():
            self.transport.close()

    # -- read timers ------------------------------------------------------------------------
    def _arm(self, seconds: float) -> None:
        self._disarm()
        self._read_timer = self.loop.call_later(seconds, self._read_timed_out)

    def _disarm(self) -> None:
        if self._read_timer is not None:
            self._read_timer.cancel()
            self._read_timer = None

    def _read_timed_out(self) -> None:
        self._read_timer = None
        if self.transport.is_closing():
            return
        if self.cycle is None or not self.cycle.response_started:
            self.transport.write(_TIMEOUT_408)
        self.transport.close()

    # -- parser callbacks -------------------------------------------------------------------
    def on_message_begin(self) -> None:
        super().on_message_begin()
        # received now: the app may start on it only after other ready callbacks
        self.scope.setdefault("state", {})[RECEIVED_AT] = time.perf_counter()
        if self._read_timer is None:  # a request's first byte after an idle keep-alive
            self._arm(self._limits.header_timeout_s)

    def on_headers_complete(self) -> None:
        self._arm(self._limits.body_timeout_s)
        self._idle_since = None
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        self._disarm()
        super().on_message_complete()

    def on_response_complete(self) -> None:
        self._idle_since = time.monotonic()
        super().on_response_complete()


class RequestLimit:
    """ASGI middleware: at most `limit` HTTP requests in the application; one more gets 503
    with `Retry-After: 1` without reaching it. Lifespan and other scopes pass through."""

    def __init__(self, app: Callable, limit: int) -> None:
        self.app = app
        self.limit = limit
        self.active = 0

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.active >= self.limit:
            await send_json(send, 503, "too many requests in progress; retry",
                            [(b"retry-after", b"1")])
            return
        self.active += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.active -= 1


def uvicorn_options(connections: ConnectionSettings) -> dict[str, Any]:
    """The uvicorn.run / uvicorn.Config keywords that put the protocol and timers in place."""
    return {"http": functools.partial(GuardedHttpProtocol, connections=connections),
            "timeout_keep_alive": connections.keep_alive_s, "limit_concurrency": None}


def guarded(app: Callable, connections: ConnectionSettings, *, service: str,
            host: str) -> Callable:
    """`app` behind the request limit and, with tokens, the bearer check; refuses
    (SystemExit, naming why) a non-loopback `host` without tokens unless
    `allow_unauthenticated_bind`, and an unreadable or malformed tokens file."""
    from .auth import BearerGate, TokenCheck, check_bind

    tokens, entries = connections.auth_tokens_file, connections.auth_token_hashes
    authenticated = tokens is not None or bool(entries)
    try:
        check_bind(service, host, authenticated=authenticated,
                   allow_unauthenticated=connections.allow_unauthenticated_bind)
        if authenticated:
            app = BearerGate(app, TokenCheck.load(tokens, entries))
    except (ValueError, OSError) as exc:  # one line on stderr, exit status 1: a start failure
        raise SystemExit(f"dual-aeb serve {service}: {exc}") from None
    return RequestLimit(app, connections.max_concurrency)


def serve(app: Callable, *, service: str, host: str, port: int,
          connections: ConnectionSettings, **uvicorn_kw: Any) -> None:
    """`uvicorn.run(app)` with the connection hygiene and access rules of `connections`."""
    import uvicorn

    uvicorn.run(guarded(app, connections, service=service, host=host), host=host, port=port,
                **uvicorn_options(connections), **uvicorn_kw)
