"""The gateway's thin FastAPI shell: `POST /v1/decide` -> `DecideService.decide`.

Well-formed decide requests are served by `gateway.fastpath.DecideFastPath` (the same call,
without FastAPI's per-request layers); the route here answers the rest and documents it.

    app = create_app(GatewaySettings(rule_url=..., mllm_urls=[...]))
    uvicorn.run(app, host="127.0.0.1", port=8100)

The service (HTTP clients, decision log, breakers) is built in the app's lifespan and shut
down in its `finally`; tests inject their own clients through `create_app`'s seams.
"""

from __future__ import annotations

import gc
import time
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import Response
from starlette.types import Receive, Scope, Send

from proto import DecideRequest, DecideResponse, Scene
from services.common import ServiceError, install_common, parse_body
from services.common.cpu import set_slice
from services.common.docs import install_docs
from services.common.fastpath import FastPathApp
from services.common.guard import HostOriginGuard
from services.common.openapi import body_schema, error_responses

from .clients import (
    HttpMllmClient,
    HttpRuleClient,
    LocalRuleClient,
    MllmClient,
    RuleClient,
)
from .config import GatewaySettings
from .decision_log import open_log
from .fastpath import DecideFastPath, id_headers
from .metrics import GatewayMetrics
from .prepare_workers import PrepareWorkers
from .service import DecideService

__all__ = ["build_service", "create_app"]

WARM_UP_SCENE = Scene.model_validate({
    "ego": {"speed": 10.0},
    "agents": [{"id": "warm-up", "category": "vehicle", "x": 15.0, "y": 0.0, "heading": 0.0,
                "length": 4.5, "width": 1.8}],
    "plan": [{"t": 0.5 * i, "x": 5.0 * i, "y": 0.0} for i in range(1, 7)],
})


class _GatewayApp(FastPathApp):
    """The gateway's app: the Host / Origin guard in front of the fast path and FastAPI."""

    guard: HostOriginGuard | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.guard is not None and scope["type"] == "http":
            refusal = self.guard.refusal(scope)
            if refusal is not None:
                await self.guard.refuse(send, *refusal)
                return
        await super().__call__(scope, receive, send)


def build_service(settings: GatewaySettings, *, rule: RuleClient | None = None,
                  local_rule: LocalRuleClient | None = None,
                  mllm: MllmClient | Sequence[MllmClient] | None = None,
                  metrics: GatewayMetrics | None = None,
                  clock: Callable[[], float] = time.perf_counter) -> DecideService:
    """A `DecideService` with HTTP clients for whatever is not given (call in a loop): one
    MLLM client per replica of `settings.mllm_urls`, each with up to `mllm_max_inflight`
    connections; `settings.prepare_workers` prepare workers (started by its `warm_up`)."""
    token = settings.upstream_token
    if rule is None:
        rule = HttpRuleClient(settings.rule_url, transport=settings.rule_client,
                              max_connections=settings.rule_max_connections, token=token)
    if mllm is None:
        mllm = [HttpMllmClient(url, max_connections=settings.mllm_max_inflight,
                               client=settings.mllm_client, token=token)
                for url in settings.mllm_urls]
    log = open_log(settings)
    local_rule = local_rule or LocalRuleClient.from_environment()
    workers = PrepareWorkers(settings.prepare_workers, limits=settings.limits,
                             digest=log is not None, nice=settings.prepare_workers_nice) \
        if settings.prepare_workers else None
    return DecideService(settings, rule=rule, local_rule=local_rule, mllm=mllm, log=log,
                         metrics=metrics, prepare_workers=workers, clock=clock)


def create_app(settings: GatewaySettings | None = None, *, rule: RuleClient | None = None,
               local_rule: LocalRuleClient | None = None,
               mllm: MllmClient | Sequence[MllmClient] | None = None,
               clock: Callable[[], float] = time.perf_counter) -> FastAPI:
    settings = settings or GatewaySettings()
    metrics = GatewayMetrics()
    limits = settings.limits
    holder: dict[str, DecideService] = {}

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        service = build_service(settings, rule=rule, local_rule=local_rule, mllm=mllm,
                                metrics=metrics, clock=clock)
        await service.warm_up(WARM_UP_SCENE)
        if settings.loop_slice_ms:  # this loop's thread (the workers started keep their own)
            set_slice(settings.loop_slice_ms)
        gc.freeze()  # start-up objects live as long as the process: keep them out of collections
        holder["service"] = service
        try:
            yield
        finally:
            holder.pop("service", None)
            await service.aclose()

    app = _GatewayApp(title="Dual-AEB gateway", version="0.1.0", lifespan=lifespan,
                      docs_url=None, redoc_url=None,
                      openapi_url="/openapi.json" if settings.docs else None)
    if settings.docs:
        install_docs(app)
    app.guard = HostOriginGuard(settings.allowed_hosts, settings.allowed_origins)
    install_common(app, registry=metrics.registry, ready=lambda: "service" in holder,
                   health=lambda: holder["service"].health())
    # well-formed /v1/decide requests skip FastAPI's per-request layers; the route below
    # answers everything else (413, 415, 422, 503) and documents the endpoint
    app.fast_path = DecideFastPath(app.call_fastapi, holder=holder, limits=limits,
                                   max_body_bytes=settings.max_body_bytes, clock=clock)

    @app.post("/v1/decide", response_model=DecideResponse,
              openapi_extra=body_schema(app, DecideRequest),
              responses=error_responses(401, 403, 413, 415, 422, 429, 503,
                                        s503="the gateway is starting or stopping, too "
                                        "many requests are in progress, or the request was "
                                        "shed under overload (Retry-After)"))
    async def decide(request: Request) -> Response:
        received_at = clock()
        body = await parse_body(request, DecideRequest, limits, settings.max_body_bytes)
        client_request_id = request.headers.get("x-request-id", "")[:128] or None
        service = holder.get("service")
        if service is None:
            raise ServiceError("the gateway is starting or stopping; retry", 503)
        decided = await service.decide_deferred(body, client_request_id=client_request_id,
                                                received_at=received_at,
                                                client=request.scope.get("state", {}).get(
                                                    "client"))
        decided.count_answer(None)
        return Response(decided.response.model_dump_json(), media_type="application/json",
                        headers=id_headers(client_request_id, decided.decision_id))

    return app
