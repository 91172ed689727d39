"""ASGI chores the hand-written layers share (the fast paths, the request limit, the bearer
and Host/Origin checks): reading a request header, answering with a whole JSON body."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, MutableMapping
from typing import Any

__all__ = ["RECEIVED_AT", "Scope", "header", "receipt_time", "send_body", "send_json"]

Scope = MutableMapping[str, Any]
# the scope's `state` key under which the HTTP protocol puts when it began reading the
# request (`time.perf_counter`), before the request waits for the event loop to reach it
RECEIVED_AT = "dual_aeb.received_at"


def receipt_time(scope: Scope, clock: Callable[[], float]) -> float:
    """When the request was received on `clock`: the protocol's stamp (`RECEIVED_AT`) where
    it set one and `clock` is `time.perf_counter`, its clock; else now."""
    stamp = scope.get("state", {}).get(RECEIVED_AT) if clock is time.perf_counter else None
    return clock() if stamp is None else stamp


def header(scope: Scope, name: bytes) -> str | None:
    """The first value of request header `name` (lower-case bytes), None when absent."""
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


async def send_body(send: Callable, status: int, body: bytes,
                    headers: Iterable[tuple[bytes, bytes]] = ()) -> None:
    """A whole answer whose body is the JSON `body`."""
    await send({"type": "http.response.start", "status": status, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
        *headers]})
    await send({"type": "http.response.body", "body": body})


async def send_json(send: Callable, status: int, detail: str | list[dict[str, Any]],
                    headers: Iterable[tuple[bytes, bytes]] = ()) -> None:
    """A whole `{"detail": ...}` answer, as `services.common.http`'s handlers write them."""
    await send_body(send, status, json.dumps({"detail": detail}, separators=(",", ":")).encode(),
                    headers)
