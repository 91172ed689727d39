"""Gateway messages (`POST /v1/decide`)."""

from __future__ import annotations

import binascii
from enum import StrEnum

from pydantic import Field, ValidationInfo, field_validator

from .common import Action, StrictModel, finite
from .limits import DEFAULT_LIMITS
from .mllm import InferResponse
from .rule import RuleDecision
from .scene import Scene

__all__ = ["DecideRequest", "DecideResponse", "DecideTimings", "FallbackReason", "Source",
           "image_head"]

IMAGE_SIGNATURES = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")  # PNG, JPEG
_BASE64_ALPHABET = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/"


def image_head(value: str) -> bytes:
    """The first 9 bytes of a standard base64 string (RFC 4648 alphabet, length a multiple
    of 4, at most two `=` and only at the end: what every encoder writes), which is checked
    whole; ValueError else. Line-wrapped and URL-safe base64 are refused, as before.

    Why not decode it all: a 40 kB frame took ~100 us to decode only to read its signature
    (measured in the gateway); checking the alphabet is one C pass over the bytes.
    """
    try:
        raw = value.encode("ascii")
    except UnicodeEncodeError:
        raise ValueError("frame is not base64: not ASCII") from None
    body = raw.rstrip(b"=")
    if len(raw) % 4 or len(raw) - len(body) > 2 or body.translate(None, _BASE64_ALPHABET):
        raise ValueError("frame is not base64: characters outside the alphabet or bad padding")
    return binascii.a2b_base64(raw[:12], strict_mode=True)


class Source(StrEnum):
    RULE = "rule"
    MLLM = "mllm"
    MLLM_CACHED = "mllm_cached"


class FallbackReason(StrEnum):
    """Why the MLLM, wanted for this request, did not decide it, or that the gateway computed
    the rule decision itself (docs/gateway.md, "Fallback reason"). `mllm_pending` and
    `mllm_saturated` say the MLLM is up and busy; the MLLM's circuit breaker counts only
    errors, absence and calls past their own deadline."""

    MLLM_PENDING = "mllm_pending"  # the stream's call runs and cannot answer in this budget
    MLLM_SATURATED = "mllm_saturated"  # mllm_max_inflight calls out: no call sent
    MLLM_TIMEOUT = "mllm_timeout"  # the call outlived its own deadline (mllm_deadline_ms)
    MLLM_ERROR = "mllm_error"  # the MLLM answered an error, or refused this input
    MLLM_UNAVAILABLE = "mllm_unavailable"  # not there (refused, 503), or its breaker is open
    RULE_SERVICE_UNAVAILABLE = "rule_service_unavailable"


class DecideRequest(StrictModel):
    stream_id: str = Field(min_length=1, max_length=128)
    timestamp: float = finite(ge=0, description="[s] stream clock")
    scene: Scene
    frame: str | None = Field(None, min_length=1, description="base64 JPEG or PNG")
    budget_ms: float | None = finite(None, gt=0, le=60_000,
                                    description="[ms] answer within this; default: gateway's")

    @field_validator("frame")
    @classmethod
    def _frame_ok(cls, value: str | None, info: ValidationInfo) -> str | None:
        limits = (info.context or {}).get("limits", DEFAULT_LIMITS)
        if value is None:
            return value
        if len(value) > limits.max_frame_bytes:
            raise ValueError(f"frame has {len(value)} base64 characters, at most "
                             f"{limits.max_frame_bytes} allowed")
        # the gateway keeps frames for later MLLM windows: refuse what the MLLM would refuse
        if not image_head(value).startswith(IMAGE_SIGNATURES):
            raise ValueError("frame is neither a PNG nor a JPEG image")
        return value


class DecideTimings(StrictModel):
    rule: float | None = Field(description="[ms]")
    mllm: float | None = Field(description="[ms]")
    total: float = Field(description="[ms]")


class DecideResponse(StrictModel):
    """The final decision (docs/gateway.md, "Arbitration"). When the MLLM's verdict counts,
    its action is read from both of its outputs: the braking head brakes (brake_probability
    >= the gateway's brake_threshold: emergency_braking, the answer's words kept in `reason`),
    the answer warns; an answer of emergency braking the head does not back is an early
    warning, and such a split verdict never lowers the rule's action."""

    action: Action
    brake: bool = Field(description="true exactly when action is emergency_braking, and then "
                        "exactly when brake_signal >= the gateway's brake_threshold")
    brake_signal: float = Field(ge=0, le=1, description="the MLLM's brake_probability when its "
                                "verdict decided (source mllm / mllm_cached), else the rule "
                                "action's signal (0.0 / 0.4 / 1.0 by default)")
    source: Source
    fallback_reason: FallbackReason | None
    rule: RuleDecision
    mllm: InferResponse | None = Field(description="the fresh verdict the arbitration "
                                       "weighed (also when the rule's action stood)")
    mllm_age_s: float | None
    timings_ms: DecideTimings
    reason: str | None = Field(None, description="why the final action is what it is: who "
                               "decided (rule, MLLM), the rule's action, the verdict's head "
                               "value and answer, and which of the two made the verdict")
