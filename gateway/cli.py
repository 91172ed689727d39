"""Serve the Dual-AEB gateway (`POST /v1/decide`).

Every setting of `gateway.config.GatewaySettings` is a flag here (`--budget-ms 40`) and an
environment variable (`DUAL_AEB_GATEWAY_BUDGET_MS=40`); a flag wins over the environment.
"""

from __future__ import annotations

import argparse
import types
import typing
from enum import Enum

from .config import GatewaySettings

__all__ = ["add_arguments", "run", "settings_from_args"]


def _flag_type(annotation: object) -> tuple[type, list[str] | None]:
    """(argparse type, choices) of a settings field's annotation (X | None -> X)."""
    if isinstance(annotation, types.UnionType):
        annotation = next(a for a in typing.get_args(annotation) if a is not type(None))
    if typing.get_origin(annotation) is typing.Literal:
        return str, [str(a) for a in typing.get_args(annotation)]
    if isinstance(annotation, type) and issubclass(annotation, Enum):
        return str, [str(m.value) for m in annotation]
    if annotation is int or annotation is float:
        return annotation, None
    return str, None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("gateway settings (also DUAL_AEB_GATEWAY_<NAME>)")
    for name, field in GatewaySettings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        help_text = f"{field.description} (default: {field.default})"
        if field.annotation is bool:
            group.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction,
                               default=None, help=help_text)
            continue
        kind, choices = _flag_type(field.annotation)
        group.add_argument(flag, dest=name, type=kind, choices=choices, default=None,
                           help=help_text)


def settings_from_args(args: argparse.Namespace) -> GatewaySettings:
    """The settings: defaults, then the environment, then the flags given."""
    given = {name: getattr(args, name) for name in GatewaySettings.model_fields
             if getattr(args, name, None) is not None}
    return GatewaySettings(**given)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from .app import create_app

    settings = settings_from_args(args)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port,
                log_level=settings.log_level, access_log=False,
                limit_concurrency=settings.max_concurrency, timeout_graceful_shutdown=5)
    return 0
