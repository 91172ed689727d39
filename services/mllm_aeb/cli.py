"""`dual-aeb serve mllm`: serve the MLLM-powered AEB (POST /v1/infer).

Every field of MLLMSettings is a flag (`--max-batch-size 4`) and an environment variable
(`DUAL_AEB_MLLM_MAX_BATCH_SIZE=4`); flags win. Without --model the embedded tiny model is
built into --cache-dir on first use.
"""

from __future__ import annotations

import argparse
import types
import typing
from pathlib import Path

__all__ = ["add_arguments", "run", "settings_from_args"]


def _flag_type(annotation: object) -> type:
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    base = args[0] if args and typing.get_origin(annotation) in (typing.Union, types.UnionType) \
        else annotation
    if typing.get_origin(base) is typing.Literal:
        return str
    return base if base in (int, float, str, Path) else str  # type: ignore[return-value]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .config import MLLMSettings  # pydantic only, no torch

    for name, info in MLLMSettings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        choices = None
        args = typing.get_args(info.annotation)
        if typing.get_origin(info.annotation) is typing.Literal:
            choices = list(args)
        default = info.default if info.default_factory is None else "(computed)"
        parser.add_argument(flag, dest=name, type=_flag_type(info.annotation), choices=choices,
                            default=argparse.SUPPRESS,
                            help=f"{info.description or ''} (default: {default})")


def settings_from_args(args: argparse.Namespace):
    from .config import MLLMSettings

    given = {k: v for k, v in vars(args).items() if k in MLLMSettings.model_fields}
    return MLLMSettings(**given)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from .app import create_app

    settings = settings_from_args(args)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")
    return 0
