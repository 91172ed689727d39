"""Serve the rule-based AEB: `dual-aeb serve rule --host H --port P [--ttc-threshold S ...]`."""

from __future__ import annotations

import argparse

from services.common.settings import add_model_arguments, settings_from_args

from .settings import RuleServiceSettings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, RuleServiceSettings)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from .app import create_app

    settings = settings_from_args(RuleServiceSettings, args)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port,
                log_level=settings.log_level, access_log=False)
    return 0
