"""Serve the rule-based AEB: `dual-aeb serve rule --host H --port P [--workers N] [--ttc-threshold
S ...]`.

With `--workers N` (default 1) uvicorn starts N worker processes on the one port, sharing its
listening socket, each accepting connections as it is free, under a supervisor that restarts
a worker that dies; the settings go to the workers as JSON in `WORKER_SETTINGS_ENV`. One
assessment runs on its worker's event loop (a fraction of a millisecond), so a worker uses
at most one core and N workers serve N cores. With one worker the app runs in this process.

The workers share a fresh metrics directory (`.metrics.worker_metrics_dir`, created before
they start and removed when the service stops), so `/metrics` from any of them reports the
sum over all; a `PROMETHEUS_MULTIPROC_DIR` already in the environment is replaced for them.
"""

from __future__ import annotations

import argparse
import atexit
import gc
import os
from collections.abc import Callable
from typing import Any

from services.common.settings import add_model_arguments, settings_from_args

from .settings import RuleServiceSettings

__all__ = ["WORKER_SETTINGS_ENV", "add_arguments", "run", "worker_app"]

WORKER_SETTINGS_ENV = "_DUAL_AEB_RULE_WORKER_SETTINGS"  # the parent's settings, as JSON


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, RuleServiceSettings)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from services.common.server import guarded, serve, uvicorn_options

    from .metrics import worker_metrics_dir

    settings = settings_from_args(RuleServiceSettings, args)
    options: dict[str, Any] = {"host": settings.host, "port": settings.port,
                               "log_level": settings.log_level, "access_log": False}
    if settings.workers > 1:
        guarded(lambda *_: None, settings.connections, service="rule",
                host=settings.host)  # refuses a bad bind before any worker starts
        os.environ[WORKER_SETTINGS_ENV] = settings.model_dump_json()
        with worker_metrics_dir():
            uvicorn.run(f"{__name__}:worker_app", factory=True, workers=settings.workers,
                        **uvicorn_options(settings.connections), **options)
        return 0
    from .app import create_app

    app = create_app(settings)
    _freeze()
    serve(app, service="rule", connections=settings.connections, **options)
    return 0


def worker_app() -> Callable:
    """One worker's app (uvicorn's factory, called in the worker): the parent's settings,
    behind the same request limit and access rules as one process, its metrics in the
    workers' directory when the parent named one."""
    from prometheus_client import multiprocess

    from services.common.server import guarded

    from .app import create_app
    from .metrics import MULTIPROC_ENV

    settings = RuleServiceSettings.model_validate_json(os.environ[WORKER_SETTINGS_ENV])
    metrics_dir = os.environ.get(MULTIPROC_ENV) or None
    if metrics_dir is not None:
        atexit.register(multiprocess.mark_process_dead, os.getpid(), metrics_dir)
    app = guarded(create_app(settings, metrics_dir=metrics_dir), settings.connections,
                  service="rule", host=settings.host)
    _freeze()
    return app


def _freeze() -> None:
    # everything built so far lives as long as the process: out of the collector's way, a
    # collection during a request walks only that request's objects, not the whole app's
    gc.freeze()
