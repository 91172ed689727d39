"""Serve the Dual-AEB gateway (`POST /v1/decide`).

Every setting of `gateway.config.GatewaySettings` is a flag here (`--budget-ms 40`,
`--allow-deescalation false`) and an environment variable (`DUAL_AEB_GATEWAY_BUDGET_MS=40`);
a flag wins over the environment. `--mllm-url URL` (alias of `--mllm-urls`) may be repeated,
one MLLM replica each: `--mllm-url http://127.0.0.1:8102 --mllm-url http://127.0.0.1:8103`;
`--mllm-url ""` runs the rule path only.
"""

from __future__ import annotations

import argparse
import contextlib

from services.common.cpu_latency import CpuLatencyRequest
from services.common.settings import add_model_arguments
from services.common.settings import settings_from_args as _settings_from_args

from .config import MLLM_URL_ALIAS, GatewaySettings

__all__ = ["add_arguments", "run", "settings_from_args"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, GatewaySettings,
                        aliases={"mllm_urls": [f"--{MLLM_URL_ALIAS.replace('_', '-')}"]})


def settings_from_args(args: argparse.Namespace) -> GatewaySettings:
    """The settings: defaults, then the environment, then the flags given."""
    return _settings_from_args(GatewaySettings, args)


def run(args: argparse.Namespace) -> int:
    from services.common.server import serve

    from .app import create_app

    settings = settings_from_args(args)
    with contextlib.ExitStack() as held:
        if settings.cpu_latency_us is not None:
            try:
                held.enter_context(CpuLatencyRequest(settings.cpu_latency_us))
            except OSError as exc:
                raise SystemExit(f"dual-aeb serve gateway: --cpu-latency-us: {exc}") from exc
        # no X-Forwarded-* rewriting (nothing here reads the client's address) and no Server
        # header: less work per request
        serve(create_app(settings), service="gateway", host=settings.host, port=settings.port,
              connections=settings.connections, log_level=settings.log_level,
              access_log=False, proxy_headers=False, server_header=False,
              timeout_graceful_shutdown=5)
    return 0
