"""Serve the rule-based AEB: `dual-aeb serve rule --host H --port P [--ttc-threshold S ...]`."""

from __future__ import annotations

import argparse
import gc

from services.common.settings import add_model_arguments, settings_from_args

from .settings import RuleServiceSettings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, RuleServiceSettings)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from .app import create_app

    settings = settings_from_args(RuleServiceSettings, args)
    app = create_app(settings)
    # everything built so far lives as long as the process: out of the collector's way, a
    # collection during a request walks only that request's objects (p99 at 200 agents
    # went from ~35 ms to ~6 ms)
    gc.freeze()
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                access_log=False)
    return 0
