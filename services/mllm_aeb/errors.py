"""Errors of the MLLM service and their HTTP status (mapped once, by `install_common`).

    ServiceError (services.common.http)
     +-- MLLMError
          +-- NotReady           503  the model is still loading; retry after /readyz is 200
          +-- QueueFull          503  max_queue requests are waiting (Retry-After: 1)
          +-- EngineClosed       503  the service is shutting down
          +-- DeadlineExceeded   504  deadline_ms passed before an answer; no more compute spent
          +-- ModelFailure       500  the model raised on a batch (a server fault, not the client's)
          +-- ClientDisconnected 499  the client left while queued; nobody reads this answer
    FrameError -> pydantic ValidationError   422  loc ["body", "frames", i]
"""

from __future__ import annotations

from pydantic_core import InitErrorDetails, PydanticCustomError, ValidationError

from services.common.http import ServiceError

from .frames import FrameError

__all__ = ["ClientDisconnected", "DeadlineExceeded", "EngineClosed", "MLLMError", "ModelFailure",
           "NotReady",
           "QueueFull", "frame_validation_error"]


class MLLMError(ServiceError):
    status = 500


class NotReady(MLLMError):
    status = 503


class QueueFull(MLLMError):
    """Overload, not failure: the answer says `Retry-After`, so a client (the gateway) can
    tell a busy service from a broken one."""

    status = 503
    headers = {"Retry-After": "1"}


class EngineClosed(MLLMError):
    status = 503


class DeadlineExceeded(MLLMError):
    status = 504


class ModelFailure(MLLMError):
    status = 500


class ClientDisconnected(MLLMError):
    status = 499  # nginx's "client closed request"


def frame_validation_error(err: FrameError) -> ValidationError:
    """A frame problem as the 422 the contract asks for, naming `frames[i]`."""
    detail = InitErrorDetails(type=PydanticCustomError("frame_invalid", err.reason),
                              loc=("frames", err.index), input="<frame>")
    return ValidationError.from_exception_data("InferRequest", [detail])
