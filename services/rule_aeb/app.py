"""The rule service's HTTP shell: `POST /v1/assess` over the pure core.

The core runs on the event loop: one assessment is a fraction of a millisecond and bounded
by the list caps, so a thread hop would cost more than it saves. A well-formed body is
answered by a fast path in front of FastAPI (`services.common.fastpath`), and so is one that
does not validate (422, the route's detail); the route answers the rest (413 / 415) and
documents the endpoint. Both go through `decide`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from fastapi import Request
from fastapi.responses import Response
from prometheus_client import CollectorRegistry, Counter, Histogram
from starlette.types import Send

from proto import (
    Action,
    Agent,
    Category,
    Ego,
    Limits,
    PlanPoint,
    PredictedPose,
    RuleDecision,
    Scene,
)
from services.common import install_common, parse_body
from services.common.asgi import Scope, send_body
from services.common.docs import install_docs
from services.common.fastpath import FastPathApp, JsonFastPath
from services.common.metrics import add_process_metrics
from services.common.openapi import body_schema, error_responses

from .decide import assess
from .metrics import worker_registry
from .settings import RuleServiceSettings

__all__ = ["create_app"]

_LATENCY_BUCKETS = (5e-5, 1e-4, 2e-4, 3e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 5e-2, 0.1, 1.0)


def _warm_up(settings: RuleServiceSettings) -> None:
    """One assessment before serving, so the first client does not pay numpy's first calls."""
    agent = Agent(id="warm-up", category=Category.VEHICLE, x=12.0, y=0.0, heading=0.0, length=4.5,
                  width=1.8, prediction=[PredictedPose(t=1.0, x=12.0, y=0.0, heading=0.0)])
    scene = Scene(ego=Ego(speed=10.0), agents=[agent, agent.model_copy(update={
        "id": "warm-up-2", "prediction": None})], plan=[PlanPoint(t=1.0, x=10.0, y=0.0)],
        drivable_area=[[[-20.0, -5.0], [50.0, -5.0], [50.0, 5.0], [-20.0, 5.0]]])
    assess(scene, settings.core)


class _AssessFastPath(JsonFastPath):
    """`POST /v1/assess` with a body that validates: `decide(scene, received_at)`."""

    def __init__(self, app: Callable, *, decide: Callable[[Scene, float], bytes],
                 limits: Limits, max_body_bytes: int) -> None:
        super().__init__(app, path="/v1/assess", model=Scene, limits=limits,
                         max_body_bytes=max_body_bytes)
        self._decide = decide

    async def answer(self, scope: Scope, scene: Scene, received_at: float, send: Send) -> bool:
        await send_body(send, 200, self._decide(scene, received_at))
        return True


def create_app(settings: RuleServiceSettings | None = None, *,
               metrics_dir: str | None = None) -> FastPathApp:
    """The rule service. `metrics_dir`, in each worker of a multi-worker service: the
    workers' shared metrics directory, so that /metrics sums over them (`.metrics`);
    without it the process's own registry (and its CPU and memory) is exported."""
    settings = settings or RuleServiceSettings()
    if metrics_dir is None:
        registry = add_process_metrics(CollectorRegistry())
        own: CollectorRegistry | None = registry
    else:
        registry, own = worker_registry(metrics_dir), None  # the files are what it exports
    compute = Histogram("dual_aeb_rule_compute_seconds", "Rule core time per assessment",
                        buckets=_LATENCY_BUCKETS, registry=own)
    request_time = Histogram("dual_aeb_rule_request_seconds",
                             "Time from reading the body to the answer ready: parsing, validation, "
                             "compute and serialisation",
                             buckets=_LATENCY_BUCKETS, registry=own)
    decisions = Counter("dual_aeb_rule_decisions_total", "Decisions by action",
                        ["action"], registry=own)
    for action in Action:
        decisions.labels(action.value)

    def decide(scene: Scene, start: float) -> bytes:
        """The decision on `scene` as the answer's body, observed in the metrics (`start`:
        when the request's body began to be read)."""
        decision = assess(scene, settings.core)
        compute.observe(decision.compute_ms / 1e3)
        decisions.labels(decision.action.value).inc()
        body = decision.model_dump_json().encode()
        request_time.observe(time.perf_counter() - start)
        return body

    _warm_up(settings)
    app = FastPathApp(title="Dual-AEB rule service", version="0.1.0",
                      description="Rule-based AEB (the quick path): Algorithm 1 of Dual-AEB.",
                      docs_url=None, redoc_url=None)
    install_common(app, registry=registry, ready=lambda: True)
    install_docs(app)
    app.fast_path = _AssessFastPath(app.call_fastapi, decide=decide, limits=settings.limits,
                                    max_body_bytes=settings.max_body_bytes)

    @app.post("/v1/assess", response_model=RuleDecision,
              openapi_extra=body_schema(app, Scene),
              responses=error_responses(413, 415, 422, 503))
    async def assess_route(request: Request) -> Response:
        start = time.perf_counter()
        scene = await parse_body(request, Scene, settings.limits, settings.max_body_bytes)
        return Response(content=decide(scene, start), media_type="application/json")

    return app
