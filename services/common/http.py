"""The thin HTTP shell shared by the rule service, the MLLM service and the gateway:
error handlers, `/healthz`, `/readyz` (its body names the answering process's pid, so that
the workers of one port can be told apart) and `/metrics`.

Exceptions and their status codes, mapped in one place (`install_common`):

    ServiceError (status attribute)
     +-- BodyTooLarge            413  the body exceeds the service's `max_body_bytes`
     +-- (service subclasses)    e.g. 503 queue full, 504 deadline passed
    pydantic.ValidationError     422  names the field: {"detail": [{"loc": [...], "msg": ...}]}

Bodies are parsed with `parse_body` from the raw bytes (pydantic-core's JSON parser, with the
service's `proto.Limits` in the validation context) instead of FastAPI's own body handling,
so that size caps and list caps apply before any work is done.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from pydantic import BaseModel, ValidationError

from proto import Limits

__all__ = ["BodyTooLarge", "ServiceError", "install_common", "parse_body"]

M = TypeVar("M", bound=BaseModel)


class ServiceError(Exception):
    """An error a client can act on; `status` is the HTTP status it maps to, `headers` what
    the answer adds (e.g. `Retry-After` on an overload 503)."""

    status: int = 400
    headers: dict[str, str] = {}

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        if status is not None:
            self.status = status


class BodyTooLarge(ServiceError):
    status = 413


def _errors(exc: ValidationError | RequestValidationError) -> list[dict[str, Any]]:
    """Pydantic errors without the offending input (it may be megabytes of base64)."""
    out = []
    for err in exc.errors():
        loc = list(err.get("loc", ()))
        if not loc or loc[0] != "body":
            loc = ["body", *loc]
        out.append({"loc": loc, "msg": err.get("msg", ""), "type": err.get("type", "")})
    return out


async def parse_body(request: Request, model: type[M], limits: Limits, max_body_bytes: int) -> M:
    """Read at most `max_body_bytes` of the request body and validate it as `model`."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > max_body_bytes:
        raise BodyTooLarge(f"body of {declared} bytes exceeds the limit of {max_body_bytes}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_body_bytes:
            raise BodyTooLarge(f"body exceeds the limit of {max_body_bytes} bytes")
        chunks.append(chunk)
    return model.model_validate_json(b"".join(chunks), context={"limits": limits})


def install_common(app: FastAPI, *, registry: CollectorRegistry,
                   ready: Callable[[], bool]) -> None:
    """Error handlers, `/healthz`, `/readyz` and `/metrics` on `app`."""

    @app.exception_handler(ValidationError)
    async def _validation(_: Request, exc: ValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": _errors(exc)})

    @app.exception_handler(RequestValidationError)
    async def _request_validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": _errors(exc)})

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
        return JSONResponse(status_code=200 if ok else 503,
                            content={"status": "ready" if ok else "not ready",
                                     "pid": os.getpid()})

    @app.get("/metrics")
    async def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
