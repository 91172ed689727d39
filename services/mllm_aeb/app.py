"""The HTTP shell: `create_app(settings, runner=None)`.

Routes: `POST /v1/infer`, and from `install_common`: `/healthz`, `/readyz` (503 until the model
is loaded), `/metrics`. Without an injected runner the model loads in a worker thread at
startup (the package's default model; where it ships none, the untrained tiny model is built
into the cache on first use), so the process answers `/healthz` at once.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from pydantic import ValidationError

from proto import InferRequest, InferResponse
from services.common.docs import install_docs
from services.common.http import install_common, parse_body
from services.common.openapi import body_schema, error_responses

from .config import MLLMSettings
from .engine import Engine
from .errors import NotReady
from .metrics import MLLMMetrics
from .service import BatchRunner, MLLMService

__all__ = ["create_app", "load_runner"]

log = logging.getLogger(__name__)


def load_runner(settings: MLLMSettings) -> BatchRunner:
    """The model named by the settings (default: `default_model_dir`) as a runner."""
    import torch

    from .config import default_model_dir
    from .model import DualAEBModel
    from .runner import ModelRunner

    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    model_dir = settings.model if settings.model is not None \
        else default_model_dir(settings.cache_dir)
    model = DualAEBModel.from_pretrained(model_dir, device=settings.device, dtype=settings.dtype)
    log.info("loaded %s from %s", model.name, model_dir)
    return ModelRunner(model, max_new_tokens=settings.max_new_tokens)


def create_app(settings: MLLMSettings | None = None, runner: BatchRunner | None = None
               ) -> FastAPI:
    settings = settings if settings is not None else MLLMSettings()
    metrics = MLLMMetrics()
    state: dict[str, MLLMService] = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        loaded = runner
        engine: Engine | None = None
        loader: asyncio.Task | None = None

        async def load() -> None:
            nonlocal engine
            try:
                model = loaded if loaded is not None else await asyncio.to_thread(
                    load_runner, settings)
            except Exception:
                log.exception("the MLLM model failed to load; /readyz stays 503")
                raise
            engine = Engine(model.run_batch, max_batch_size=settings.max_batch_size,
                            max_wait_ms=settings.max_wait_ms, max_queue=settings.max_queue,
                            metrics=metrics)
            engine.start()
            state["service"] = MLLMService(runner=model, engine=engine, settings=settings)

        loader = asyncio.create_task(load())
        if runner is not None:
            await loader
        try:
            yield
        finally:
            state.pop("service", None)
            loader.cancel()
            try:
                await loader
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - shutting down
                pass
            if engine is not None:
                await engine.close()

    app = FastAPI(title="Dual-AEB MLLM service", version="0.1.0", lifespan=lifespan,
                  docs_url=None, redoc_url=None)
    app.state.metrics = metrics
    app.state.mllm = state
    install_common(app, registry=metrics.registry, ready=lambda: "service" in state)
    install_docs(app)

    @app.post("/v1/infer", response_model=InferResponse,
              openapi_extra=body_schema(app, InferRequest),
              responses=error_responses(413, 415, 422, 503, 504, s503="model loading, "
                                        "queue full, or too many requests in progress "
                                        "(Retry-After)"))
    async def infer(request: Request) -> InferResponse:
        received = time.monotonic()
        try:
            body = await parse_body(request, InferRequest, settings.limits,
                                    settings.max_body_bytes)
        except ValidationError:
            metrics.outcome("unknown", "invalid")
            raise
        service = state.get("service")
        if service is None:
            metrics.outcome(body.mode.value, "not_ready")
            raise NotReady("the model is still loading; retry when /readyz answers 200")
        return await service.infer(body, received_at=received,
                                   is_disconnected=request.is_disconnected)

    return app
