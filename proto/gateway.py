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

IMAGE_SIGNATURES = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")  # PNG, JPEG

__all__ = ["DecideRequest", "DecideResponse", "DecideTimings", "FallbackReason", "Source"]


class Source(StrEnum):
    RULE = "rule"
    MLLM = "mllm"
    MLLM_CACHED = "mllm_cached"


class FallbackReason(StrEnum):
    MLLM_TIMEOUT = "mllm_timeout"
    MLLM_ERROR = "mllm_error"
    MLLM_UNAVAILABLE = "mllm_unavailable"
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
        try:
            head = binascii.a2b_base64(value, strict_mode=True)[:8]
        except binascii.Error as exc:
            raise ValueError(f"frame is not base64: {exc}") from None
        if not head.startswith(IMAGE_SIGNATURES):
            raise ValueError("frame is neither a PNG nor a JPEG image")
        return value


class DecideTimings(StrictModel):
    rule: float | None = Field(description="[ms]")
    mllm: float | None = Field(description="[ms]")
    total: float = Field(description="[ms]")


class DecideResponse(StrictModel):
    action: Action
    brake: bool
    brake_signal: float = Field(ge=0, le=1)
    source: Source
    fallback_reason: FallbackReason | None
    rule: RuleDecision
    mllm: InferResponse | None
    mllm_age_s: float | None
    timings_ms: DecideTimings
    reason: str | None = Field(None, description="why the final action is what it is")
