"""The gateway's fast path: the happy path of `POST /v1/decide` without FastAPI's layers.

A well-formed body is parsed here and given to the same `DecideService.decide_deferred` the
route calls (with prepare workers, the body goes unparsed to `DecideService.decide_body`); a
body that does not validate is answered 422 here with the route's detail (with workers, the
detail the worker found: the loop does not parse a body to refuse it); a request the
stream's state refuses, or a service not ready, goes on to the FastAPI route
(`services.common.fastpath`), which answers 413 / 415 / 403 / 422 / 429 / 503 as documented;
a request shed under overload is answered 503 here.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

from pydantic import ValidationError
from starlette.types import Send

from proto import DecideRequest, DecideResponse, Limits
from services.common.asgi import Scope, header, send_body, send_json
from services.common.fastpath import JsonFastPath
from services.common.http import Overloaded, ServiceError

from .prepare import Invalid

if TYPE_CHECKING:
    from .service import Decided

__all__ = ["DecideFastPath", "id_headers"]


class DecideFastPath(JsonFastPath):
    def __init__(self, app: Callable, *, holder: dict, limits: Limits, max_body_bytes: int,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        super().__init__(app, path="/v1/decide", model=DecideRequest, limits=limits,
                         max_body_bytes=max_body_bytes, clock=clock)
        self._holder = holder  # {"service": DecideService} while the app is up

    async def _answered(self, scope: Scope, body: bytes, received_at: float,
                        send: Send) -> bool:
        service = self._holder.get("service")
        if service is None or not service.has_prepare_workers:
            return await super()._answered(scope, body, received_at, send)
        return await self._decided(scope, send, functools.partial(  # the body unparsed
            service.decide_body, body, received_at=received_at))

    async def answer(self, scope: Scope, request: DecideRequest, received_at: float,
                     send: Send) -> bool:
        service = self._holder.get("service")
        if service is None:
            return False
        return await self._decided(scope, send, functools.partial(
            service.decide_deferred, request, received_at=received_at))

    async def _decided(self, scope: Scope, send: Send,
                       decide: Callable[..., Awaitable[Decided | Invalid | None]]) -> bool:
        """Answer with `decide(client_request_id=..., client=...)`, or decline (False) when
        the stream's state refuses the request (ValidationError, ServiceError), which the
        route answers (422 naming the field, 403, 429). A request shed (`Overloaded`) is
        answered here, 503 at once, and a body a worker found invalid (`Invalid`) 422 with
        its detail: the route would parse it."""
        client_request_id = (header(scope, b"x-request-id") or "")[:128] or None
        try:
            decided = await decide(client_request_id=client_request_id,
                                   client=scope.get("state", {}).get("client"))
        except Overloaded as exc:
            await send_json(send, exc.status, str(exc), [
                (name.lower().encode(), value.encode()) for name, value in exc.headers.items()])
            return True
        except (ValidationError, ServiceError):
            return False
        if decided is None:
            return False
        if isinstance(decided, Invalid):
            await send_json(send, 422, decided.detail)
            return True
        await self._send(send, client_request_id, *decided)
        return True

    async def _send(self, send: Send, client_request_id: str | None,
                    response: DecideResponse, count: Callable[[float | None], None],
                    decision_id: str) -> None:
        done_at = None
        try:  # (logged already; the metrics can wait until the answer has left)
            answer = response.model_dump_json().encode()
            done_at = self._clock()
            await send_body(send, 200, answer, [
                (name.encode(), value.encode("latin-1", "replace")) for name, value
                in id_headers(client_request_id, decision_id).items()])
        finally:
            count(done_at)


def id_headers(client_request_id: str | None, decision_id: str) -> dict[str, str]:
    """The answer's id headers: `x-request-id` echoes the client's (the gateway's id when it
    sent none), `x-decision-id` is the gateway's own, the decision log's `request_id`."""
    return {"x-request-id": client_request_id or decision_id, "x-decision-id": decision_id}
