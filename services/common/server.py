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
- `max_header_bytes`: a request line and headers longer than this are answered 431 and the
  connection closed (httptools buffers a header until it ends, so one endless header would
  otherwise grow without bound until the header timeout). Counted over the reads that
  carry headers only; the read in which a request begins is not counted, so the bound is
  this plus one read.
- `max_connections`: above it, each new connection closes the longest-idle one (idle: no
  request in the application; a half-sent request counts as idle since its first byte), so a
  client that sends a complete request promptly is never refused for lack of sockets.
- `max_concurrency`: complete requests inside the application at once, counted by
  `RequestLimit` (a request still sending its body does not count); one more is answered
  503 with `Retry-After` at once.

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
_TOO_LARGE_431 = (b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: text/plain; "
                  b"charset=utf-8\r\ncontent-length: 25\r\nconnection: close\r\n\r\n"
                  b"request headers too large")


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
        self._in_head = False  # a request has begun and its headers are not complete
        self._head_bytes = 0  # [bytes] read while in a request's head (not its first read)

    # -- connection life ------------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._idle_since = time.monotonic()
        self._arm(self._limits.header_timeout_s)
        if len(self.connections) > self._limits.max_connections:
            self._evict_longest_idle()

    def data_received(self, data: bytes) -> None:
        in_head = self._in_head  # (a read in which a request begins is not counted)
        super().data_received(data)
        if in_head and self._in_head:
            self._head_bytes += len(data)
            if self._head_bytes > self._limits.max_header_bytes \
                    and not self.transport.is_closing():
                self._disarm()
                self.transport.write(_TOO_LARGE_431)
                self.transport.close()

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
        self._in_head, self._head_bytes = True, 0
        # received now: the app may start on it only after other ready callbacks
        self.scope.setdefault("state", {})[RECEIVED_AT] = time.perf_counter()
        if self._read_timer is None:  # a request's first byte after an idle keep-alive
            self._arm(self._limits.header_timeout_s)

    def on_headers_complete(self) -> None:
        self._in_head = False
        self._arm(self._limits.body_timeout_s)
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        self._disarm()
        self._idle_since = None  # (a request still sending its body stays idle: evictable)
        super().on_message_complete()

    def on_response_complete(self) -> None:
        self._idle_since = time.monotonic()
        super().on_response_complete()


class RequestLimit:
    """ASGI middleware: at most `limit` HTTP requests in the application; one more gets 503
    with `Retry-After: 1`. Lifespan and other scopes pass through.

    A request counts once it is complete: at once when it has no body, else when the
    application reads its last body byte. One still sending its body costs nothing but its
    socket, and is bounded by `body_timeout_s`; counted from its headers, a few hundred
    bodies left half-sent would refuse every other client until they time out. A request
    over the limit when its body is complete is answered the 503 then, and the application
    sees the client leave (`http.disconnect`; what it sends after is dropped). An answer
    the application gives before reading the body (413 on the declared length) is not
    counted."""

    def __init__(self, app: Callable, limit: int) -> None:
        self.app = app
        self.limit = limit
        self.active = 0

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if not _has_body(scope):
            if not self._admit():
                await _refuse(send)
                return
            try:
                await self.app(scope, receive, send)
            finally:
                self.active -= 1
            return
        counted = refused = False

        async def receive_counted() -> dict:
            nonlocal counted, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request" and not message.get("more_body", False) \
                    and not counted:
                if not self._admit():
                    refused = True
                    await _refuse(send)
                    return {"type": "http.disconnect"}
                counted = True
            return message

        async def send_unless_refused(message: dict) -> None:
            if not refused:
                await send(message)

        try:
            await self.app(scope, receive_counted, send_unless_refused)
        finally:
            if counted:
                self.active -= 1

    def _admit(self) -> bool:
        if self.active >= self.limit:
            return False
        self.active += 1
        return True


def _has_body(scope: Scope) -> bool:
    """Whether the request carries a body (HTTP/1.1: a Transfer-Encoding, or a
    Content-Length above 0)."""
    for name, value in scope.get("headers", ()):
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip() != b"0"):
            return True
    return False


async def _refuse(send: Callable) -> None:
    await send_json(send, 503, "too many requests in progress; retry", [(b"retry-after", b"1")])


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
