"""The Dual-AEB gateway: the front door the AD stack POSTs to (`POST /v1/decide`).

    from gateway import GatewaySettings, build_service, create_app
    from gateway.arbitration import ArbitrationConfig, Verdict, arbitrate   # pure, no I/O

`gateway.arbitration` imports only pydantic and `proto`; nothing here imports torch.
"""

from .arbitration import ArbitrationConfig, Final, Verdict, arbitrate
from .config import GatewaySettings

__all__ = [
    "ArbitrationConfig",
    "DecideService",
    "Final",
    "GatewaySettings",
    "Verdict",
    "arbitrate",
    "build_service",
    "create_app",
]


def __getattr__(name: str) -> object:
    # the service and the app pull in httpx and fastapi: import them only when asked for
    if name == "DecideService":
        from .service import DecideService
        return DecideService
    if name in ("build_service", "create_app"):
        from . import app
        return getattr(app, name)
    raise AttributeError(f"module 'gateway' has no attribute {name!r}")
