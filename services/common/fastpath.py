"""An ASGI layer that serves the happy path of one JSON `POST` route itself.

Why: FastAPI's per-request machinery (routing, dependency solving, its exception layers)
costs a few tenths of a millisecond a request, a large share of a service whose work takes
one or two. A fast path reads a well-formed body itself and answers it, and answers a body
that does not validate 422 with the route's own detail (`services.common.http.error_detail`):
parsing it a second time in the route would double what a malformed body costs the loop.
Anything else goes on to the FastAPI app unchanged: other routes, and any request the fast
path declines (a body over the limit, a service not ready); for those the body read so far
is replayed, so the app's route and the shared handlers (`services.common.install_common`)
give their usual 413 / 415 / 503 answers and the route stays what OpenAPI documents.
A body declared longer than the limit goes to the app unread. An exception in `answer`
(after the body validated: a bug) is a 500 from the server, not a 422.

    class Answer(JsonFastPath):
        async def answer(self, scope, parsed, received_at, send) -> bool:
            ...   # return False to decline (before sending anything), else send
                  # (services.common.asgi.send_body)

    Answer(app, path="/v1/x", model=Request, limits=limits, max_body_bytes=...)

The body is validated here, as the route validates it (`services.common.http.validate_body`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, MutableMapping
from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel, ValidationError
from starlette.types import Receive, Send

from proto import Limits

from .asgi import Scope, header, receipt_time, send_json
from .http import error_detail, is_json, validate_body

__all__ = ["FastPathApp", "JsonFastPath"]

Message = MutableMapping[str, Any]


class JsonFastPath:
    """Serves `POST path` with a JSON body of at most `max_body_bytes` that validates as
    `model` under `limits` through `answer`; passes every other request, and each one
    `answer` declines, to `app`."""

    def __init__(self, app: Callable, *, path: str, model: type[BaseModel], limits: Limits,
                 max_body_bytes: int, clock: Callable[[], float] = time.perf_counter) -> None:
        self.app = app
        self.path = path
        self._model = model
        self._limits = limits
        self._max = max_body_bytes
        self._clock = clock

    async def answer(self, scope: Scope, parsed: Any, received_at: float, send: Send) -> bool:
        """Answer the request (its body `parsed`, an instance of `model`) and return True,
        or return False without sending anything: the app then answers it."""
        raise NotImplementedError

    async def _answered(self, scope: Scope, body: bytes, received_at: float,
                        send: Send) -> bool:
        try:
            parsed = validate_body(body, self._model, self._limits)
        except ValidationError as exc:  # the route's answer, naming the field
            await send_json(send, 422, error_detail(exc))
            return True
        return await self.answer(scope, parsed, received_at, send)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] != self.path \
                or scope["method"] != "POST" or not is_json(header(scope, b"content-type") or ""):
            await self.app(scope, receive, send)  # (the route answers 415 for a non-JSON body)
            return
        declared = header(scope, b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self._max:
            await self.app(scope, receive, send)  # (413 before reading it)
            return
        received_at = receipt_time(scope, self._clock)
        chunks: list[bytes] = []
        size, more = 0, True
        while more and size <= self._max:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            chunk = message.get("body", b"")
            chunks.append(chunk)
            size += len(chunk)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        if size <= self._max and await self._answered(scope, body, received_at, send):
            return
        await self.app(scope, _replay(body, more, receive), send)


class FastPathApp(FastAPI):
    """FastAPI with a `JsonFastPath` in front of all of it: a request the fast path answers
    skips FastAPI's own per-request work too (its telemetry check and Starlette's error
    middleware; an exception there still becomes a 500: uvicorn answers it). Build the fast
    path on `call_fastapi`, then set `fast_path`."""

    fast_path: JsonFastPath | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.fast_path is None:
            await super().__call__(scope, receive, send)
        else:
            await self.fast_path(scope, receive, send)

    async def call_fastapi(self, scope: Scope, receive: Receive, send: Send) -> None:
        """FastAPI itself: where the fast path sends everything it does not answer."""
        await super().__call__(scope, receive, send)


def _replay(body: bytes, more: bool, receive: Receive) -> Receive:
    """A `receive` that first hands back what was already read, then the rest."""
    sent = False

    async def replayed() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": more}
        return await receive()

    return replayed
