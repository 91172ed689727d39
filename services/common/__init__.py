"""What every Dual-AEB HTTP service shares: body limits, validation errors, probes, metrics."""

from .http import (
    BodyTooLarge,
    ServiceError,
    install_common,
    parse_body,
)

__all__ = ["BodyTooLarge", "ServiceError", "install_common", "parse_body"]
