"""`dual-aeb serve mllm`: serve the MLLM-powered AEB (POST /v1/infer).

Every field of MLLMSettings is a flag (`--max-batch-size 4`) and an environment variable
(`DUAL_AEB_MLLM_MAX_BATCH_SIZE=4`); flags win. Without --model the embedded tiny model is
built into --cache-dir on first use.
"""

from __future__ import annotations

import argparse

from services.common.settings import add_model_arguments
from services.common.settings import settings_from_args as _settings_from_args

from .config import MLLMSettings  # pydantic only, no torch

__all__ = ["add_arguments", "run", "settings_from_args"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, MLLMSettings)


def settings_from_args(args: argparse.Namespace) -> MLLMSettings:
    """The settings: defaults, then the environment, then the flags given."""
    return _settings_from_args(MLLMSettings, args)


def run(args: argparse.Namespace) -> int:
    from services.common.cpu import run_when_idle
    from services.common.server import serve

    from .app import create_app

    settings = settings_from_args(args)
    if settings.cpu_idle:  # before torch starts its threads: they inherit it
        run_when_idle()
    serve(create_app(settings), service="mllm", host=settings.host, port=settings.port,
          connections=settings.connections, log_level="info", access_log=False)
    return 0
