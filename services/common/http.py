"""The thin HTTP shell shared by the rule service, the MLLM service and the gateway:
error handlers, `/healthz`, `/readyz` (its body names the answering process's pid, so that
the workers of one port can be told apart) and `/metrics`.

Exceptions and their status codes, mapped in one place (`install_common`):

    ServiceError (status attribute)
     +-- BodyTooLarge            413  the body exceeds the service's `max_body_bytes`
     +-- UnsupportedMediaType    415  a body without `Content-Type: application/json`
     +-- Overloaded              503  shed: no answer possible within its budget (Retry-After)
     +-- (service subclasses)    e.g. 503 queue full, 504 deadline passed
    pydantic.ValidationError     422  names the field: {"detail": [{"loc": [...], "msg": ...}]}
                                      (a key given twice in one JSON object is one: the
                                      client meant one of the values, and nothing says which;
                                      past `MAX_LISTED_ERRORS`, one entry counts the rest)
    starlette ClientDisconnect   the client left mid-body: nothing to answer, nothing logged

Bodies are parsed with `parse_body` from the raw bytes (pydantic-core's JSON parser, with the
service's `proto.Limits` in the validation context) instead of FastAPI's own body handling,
so that size caps and list caps apply before any work is done.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from typing import Any, TypeVar

import jiter
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from pydantic import BaseModel, ValidationError
from pydantic_core import InitErrorDetails, PydanticCustomError
from starlette.requests import ClientDisconnect

from proto import Limits

__all__ = ["MAX_LISTED_ERRORS", "BodyTooLarge", "Overloaded", "ServiceError",
           "UnsupportedMediaType", "check_content_type", "error_detail", "install_common",
           "is_json", "parse_body", "reject_duplicate_keys", "validate_body"]

M = TypeVar("M", bound=BaseModel)

MAX_LISTED_ERRORS = 50  # a 422 names at most this many errors, then counts the others
_SEPARATORS = frozenset("[, \t\r\n")  # between the objects of a JSON list


class ServiceError(Exception):
    """An error a client can act on; `status` is the HTTP status it maps to, `headers` what
    the answer adds (e.g. `Retry-After` on an overload 503)."""

    status: int = 400
    headers: dict[str, str] = {}

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        if status is not None:
            self.status = status


class Overloaded(ServiceError):
    """More work than can be done within the request's budget: it is shed, answered at once
    (503 with Retry-After) instead of late."""

    status = 503
    headers = {"Retry-After": "1"}


class BodyTooLarge(ServiceError):
    status = 413


class UnsupportedMediaType(ServiceError):
    status = 415


def is_json(content_type: str) -> bool:
    """`application/json`, with or without parameters (`; charset=utf-8`)."""
    return content_type.partition(";")[0].strip().lower() == "application/json"


def check_content_type(content_type: str | None) -> None:
    """415 unless the body is declared JSON: a web page's `text/plain` POST (which a browser
    sends cross-origin without asking) never reaches a decision."""
    if content_type is None or not is_json(content_type):
        raise UnsupportedMediaType(f"Content-Type must be application/json, got "
                                   f"{content_type or 'none'!r}")


# jiter's report of a repeated key: the key as the body spells it, escapes and all
_DUPLICATE = re.compile(r'Detected duplicate key "(.*)" at line \d+ column \d+\Z', re.DOTALL)


def reject_duplicate_keys(body: bytes, title: str, *, parsed: bool = False) -> None:
    """Raise a 422 ValidationError naming the key when a JSON object in `body` repeats one
    (pydantic's parser keeps the last). Bodies that are not JSON pass: the model's own
    validation names their error. With `parsed` (the body is JSON: the model parsed it),
    any other refusal of the parser's is one too (`json_invalid`, its message given), so a
    parser whose message no longer reads as below fails closed, not open.

    jiter (the parser pydantic-core uses, as its own package) refuses a repeat while it
    parses, naming the first one in document order; the values it builds are dropped."""
    try:
        jiter.from_json(body, catch_duplicate_keys=True)
    except ValueError as exc:
        repeated = _DUPLICATE.match(str(exc))
        if repeated is not None:
            key = json.loads(f'"{repeated.group(1)}"')  # (the escapes resolved)
            details = InitErrorDetails(type=PydanticCustomError(
                "duplicate_key", "key {key!r} appears twice in one JSON object", {"key": key}),
                loc=(key,), input=key)
        elif parsed:
            details = InitErrorDetails(type=PydanticCustomError(
                "json_invalid", "Invalid JSON: {error}", {"error": str(exc)[:200]}),
                loc=(), input=None)
        else:
            return  # not JSON, or nested too deep
        raise ValidationError.from_exception_data(title, [details]) from None


def error_detail(exc: ValidationError | RequestValidationError) -> list[dict[str, Any]]:
    """A 422's `detail`: pydantic's errors without the offending input (it may be megabytes
    of base64), the first `MAX_LISTED_ERRORS` of them, then one `errors_truncated` entry
    saying how many more. A body of a hundred thousand unknown keys has as many errors:
    pydantic-core writes them as JSON at a tenth of what building them as Python objects
    costs, and only the first few are read back."""
    if isinstance(exc, ValidationError):
        count = exc.error_count()
        errors = _first_errors(exc, MAX_LISTED_ERRORS)
    else:
        errors = list(exc.errors())
        count = len(errors)
    out = []
    for err in errors[:MAX_LISTED_ERRORS]:
        loc = list(err.get("loc", ()))
        if not loc or loc[0] != "body":
            loc = ["body", *loc]
        out.append({"loc": loc, "msg": err.get("msg", ""), "type": err.get("type", "")})
    if count > MAX_LISTED_ERRORS:
        out.append({"loc": ["body"], "type": "errors_truncated",
                    "msg": f"{count - MAX_LISTED_ERRORS} more errors not listed"})
    return out


def _first_errors(exc: ValidationError, n: int) -> list[dict[str, Any]]:
    """The first `n` of `exc`'s errors, read from its JSON (a list of objects)."""
    text = exc.json(include_url=False, include_context=False, include_input=False)
    decoder, errors, at = json.JSONDecoder(), list[dict[str, Any]](), 0
    while len(errors) < n:
        while at < len(text) and text[at] in _SEPARATORS:  # past "[", or "," and spaces
            at += 1
        if at >= len(text) or text[at] == "]":
            break
        error, at = decoder.raw_decode(text, at)
        errors.append(error)
    return errors


async def parse_body(request: Request, model: type[M], limits: Limits, max_body_bytes: int) -> M:
    """Read at most `max_body_bytes` of the request body and validate it as `model`."""
    check_content_type(request.headers.get("content-type"))
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > max_body_bytes:
        raise BodyTooLarge(f"body of {declared} bytes exceeds the limit of {max_body_bytes}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_body_bytes:
            raise BodyTooLarge(f"body exceeds the limit of {max_body_bytes} bytes")
        chunks.append(chunk)
    return validate_body(b"".join(chunks), model, limits)


def validate_body(body: bytes, model: type[M], limits: Limits) -> M:
    """`body` validated as `model` under `limits`, a key given twice refused; raises
    pydantic's ValidationError (422). What every route and fast path parses with."""
    parsed = model.model_validate_json(body, context={"limits": limits})
    reject_duplicate_keys(body, model.__name__, parsed=True)
    return parsed


def install_common(app: FastAPI, *, registry: CollectorRegistry,
                   ready: Callable[[], bool],
                   health: Callable[[], dict[str, Any]] | None = None) -> None:
    """Error handlers, `/healthz`, `/readyz` and `/metrics` on `app`. `health()`, when
    given, adds to a ready service's /readyz body (its `status` may say `degraded`: still
    200, the service answers)."""

    @app.exception_handler(ValidationError)
    async def _validation(_: Request, exc: ValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": error_detail(exc)})

    @app.exception_handler(RequestValidationError)
    async def _request_validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": error_detail(exc)})

    @app.exception_handler(ClientDisconnect)
    async def _gone(_: Request, __: ClientDisconnect) -> Response:
        return Response(status_code=400)  # the client is gone: nobody reads it

    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse(status_code=exc.status, content={"detail": str(exc)},
                            headers=exc.headers or None)

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz")
    async def readyz() -> JSONResponse:
        ok = ready()  # the pid tells a service's worker processes apart
        body: dict[str, Any] = {"status": "ready" if ok else "not ready", "pid": os.getpid()}
        if ok and health is not None:
            body.update(health())
        return JSONResponse(status_code=200 if ok else 503, content=body)

    @app.get("/metrics", response_class=PlainTextResponse, responses={
        200: {"description": "Prometheus text exposition", "content": {"text/plain": {}}}})
    async def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
