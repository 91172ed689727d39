"""The MLLM-powered AEB (the slow path): LLaVA-OneVision + `<AEB>` + a braking head, served.

Importing this package loads no torch; `DualAEBModel`, `ModelRunner`, `build_tiny` and
`load_runner` import it when first touched.

    app = create_app(MLLMSettings(model=DIR), runner=None)     # the HTTP service
    async with Engine(runner.run_batch, ...) as engine:         # in process
        service = MLLMService(runner=runner, engine=engine, settings=settings)
        response = await service.infer(proto.InferRequest(...))
"""

from __future__ import annotations

import importlib
from typing import Any

from .config import MLLMSettings
from .engine import Engine, Served, schedule
from .errors import (
    ClientDisconnected,
    DeadlineExceeded,
    EngineClosed,
    MLLMError,
    ModelFailure,
    NotReady,
    QueueFull,
)
from .frames import FrameError, Preprocessing, decode_frames, encode_frame
from .jobs import Job, Result
from .service import BatchRunner, MLLMService

__all__ = [
    "BatchRunner",
    "BrakeHead",
    "ClientDisconnected",
    "DeadlineExceeded",
    "DualAEBModel",
    "Engine",
    "EngineClosed",
    "FrameError",
    "Job",
    "MLLMError",
    "MLLMService",
    "MLLMSettings",
    "ModelFailure",
    "ModelRunner",
    "NotReady",
    "Preprocessing",
    "QueueFull",
    "Result",
    "Served",
    "build_tiny",
    "create_app",
    "decode_frames",
    "encode_frame",
    "ensure_tiny",
    "load_runner",
    "schedule",
]

_LAZY = {"BrakeHead": ".model", "DualAEBModel": ".model", "ModelRunner": ".runner",
         "build_tiny": ".tiny", "ensure_tiny": ".tiny", "create_app": ".app",
         "load_runner": ".app"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
