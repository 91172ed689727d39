"""`services.common.fastpath`: what the fast path answers, and what it hands on intact."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import pytest
from pydantic import BaseModel

from proto import DEFAULT_LIMITS
from services.common.asgi import RECEIVED_AT, send_body
from services.common.fastpath import JsonFastPath

MAX = 64
OK = b'{"ok":true}'


class _Inner:
    """The app behind the fast path: records each request and the body it could read."""

    def __init__(self) -> None:
        self.seen: list[tuple[str, bytes]] = []

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        body, more = b"", True
        while more:
            message = await receive()
            body += message.get("body", b"")
            more = message.get("more_body", False)
        self.seen.append((scope["path"], body))
        await send_body(send, 200, b'{"from":"app"}')


class _Ok(BaseModel):
    ok: bool


class _EchoOk(JsonFastPath):
    """Answers bodies that say `{"ok": true}`, declines every other."""

    def __init__(self, app: Any) -> None:
        super().__init__(app, path="/v1/x", model=_Ok, limits=DEFAULT_LIMITS, max_body_bytes=MAX)

    async def answer(self, scope: Any, parsed: _Ok, received_at: float, send: Any) -> bool:
        if not parsed.ok:
            return False
        await send_body(send, 200, b'{"from":"fast"}')
        return True


def _call(app: Any, *, path: str = "/v1/x", method: str = "POST",
          content_type: bytes | None = b"application/json",
          chunks: tuple[bytes, ...] = (OK,), declared: int | None = None,
          gone_after: int | None = None, state: dict | None = None
          ) -> tuple[int, bytes] | None:
    """(status, body) of the answer; None when nothing was sent. `declared`: a
    Content-Length header; `gone_after`: the client leaves after that many chunks; `state`:
    the scope's, as the HTTP protocol sets it."""
    headers = [] if content_type is None else [(b"content-type", content_type)]
    if declared is not None:
        headers.append((b"content-length", str(declared).encode()))
    scope = {"type": "http", "path": path, "method": method, "headers": headers}
    if state is not None:
        scope["state"] = state
    pending = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1}
               for i, c in enumerate(chunks)][:gone_after]
    sent: list[dict] = []

    async def receive() -> dict:
        return pending.pop(0) if pending else {"type": "http.disconnect"}

    async def send(message: dict) -> None:
        sent.append(message)

    asyncio.run(app(scope, receive, send))
    if not sent:
        return None
    return sent[0]["status"], b"".join(m.get("body", b"") for m in sent[1:])


def test_a_body_it_answers_never_reaches_the_app() -> None:
    inner = _Inner()
    fast = _EchoOk(inner)
    assert _call(fast, chunks=(OK[:4], OK[4:])) == (200, b'{"from":"fast"}')
    assert inner.seen == []


@pytest.mark.parametrize("chunks", [(b'{"ok":false}',), (b'{"ok":', b"false}"),
                                    (b"x" * 40, b"y" * 40, b"z" * 40)])  # the last: over MAX
def test_a_declined_or_oversized_body_reaches_the_app_whole(
        chunks: tuple[bytes, ...]) -> None:
    inner = _Inner()
    fast = _EchoOk(inner)
    assert _call(fast, chunks=chunks) == (200, b'{"from":"app"}')
    assert inner.seen == [("/v1/x", b"".join(chunks))]


@pytest.mark.parametrize(("chunks", "error"), [
    ((b'{"ok":"maybe"}',), "bool_parsing"), ((b'{"ok":', b'"maybe"}'), "bool_parsing"),
    ((b'{"ok":true,"ok":true}',), "duplicate_key"), ((b"{",), "json_invalid")])
def test_an_invalid_body_is_422_naming_the_field_without_reaching_the_app(
        chunks: tuple[bytes, ...], error: str) -> None:
    """As the route answers it (`error_detail`), without the route parsing it again."""
    inner = _Inner()
    answer = _call(_EchoOk(inner), chunks=chunks)
    assert answer is not None and answer[0] == 422
    detail = json.loads(answer[1])["detail"]
    assert detail[0]["type"] == error and detail[0]["loc"][0] == "body"
    assert inner.seen == []


@pytest.mark.parametrize("call", [{"path": "/v1/y"}, {"method": "PUT"},
                                  {"content_type": b"text/plain"}, {"content_type": None}])
def test_other_routes_methods_and_media_types_go_to_the_app(call: dict) -> None:
    inner = _Inner()
    fast = _EchoOk(inner)
    assert _call(fast, **call) == (200, b'{"from":"app"}')
    assert inner.seen == [(call.get("path", "/v1/x"), OK)]


def test_a_body_declared_over_the_limit_goes_to_the_app_unread() -> None:
    inner = _Inner()
    fast = _EchoOk(inner)
    assert _call(fast, declared=MAX + 1) == (200, b'{"from":"app"}')
    assert inner.seen == [("/v1/x", OK)]  # all of it still there for the app to read
    inner.seen.clear()
    assert _call(fast, declared=len(OK)) == (200, b'{"from":"fast"}')
    assert inner.seen == []


def test_a_client_leaving_mid_body_gets_nothing_and_reaches_nothing() -> None:
    inner = _Inner()
    fast = _EchoOk(inner)
    assert _call(fast, chunks=(OK[:4], OK[4:]), gone_after=1) is None
    assert inner.seen == []


class _Timed(JsonFastPath):
    """Answers every valid body, keeping the `received_at` it was given."""

    def __init__(self, app: Any, clock: Any = time.perf_counter) -> None:
        super().__init__(app, path="/v1/x", model=_Ok, limits=DEFAULT_LIMITS, max_body_bytes=MAX,
                         clock=clock)
        self.received: list[float] = []

    async def answer(self, scope: Any, parsed: _Ok, received_at: float, send: Any) -> bool:
        self.received.append(received_at)
        await send_body(send, 200, b'{"from":"fast"}')
        return True


def test_the_request_counts_from_when_the_protocol_began_reading_it() -> None:
    # the HTTP protocol stamps the scope (services.common.server.GuardedHttpProtocol): a
    # request that waited for the event loop is timed from its receipt, not from the app
    fast = _Timed(_Inner())
    stamp = time.perf_counter() - 0.02
    _call(fast, state={RECEIVED_AT: stamp})
    assert fast.received == [stamp]
    assert _call(fast) == (200, b'{"from":"fast"}')  # no stamp: now
    assert fast.received[1] > stamp + 0.02
    # a fast path on a clock of its own (a test's) cannot read the protocol's: now, on it
    own = _Timed(_Inner(), clock=lambda: 7.0)
    _call(own, state={RECEIVED_AT: stamp})
    assert own.received == [7.0]
