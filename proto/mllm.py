"""MLLM inference messages (`POST /v1/infer`)."""

from __future__ import annotations

from typing import Any

from pydantic import Field, ValidationInfo, field_validator

from .common import Action, Mode, StrictModel, finite
from .images import Frame
from .limits import DEFAULT_LIMITS

__all__ = ["Answers", "InferRequest", "InferResponse", "InferTimings"]


class InferRequest(StrictModel):
    stream_id: str = Field(min_length=1, max_length=128)
    frames: list[Frame] = Field(min_length=1, fail_fast=True,
                                description="base64 JPEG or PNG, oldest first, each whole "
                                "(proto/images.py says what is checked)")
    aeb_prompt: str = Field("", description="the rule decision in words")
    mode: Mode = Mode.DECISION
    deadline_ms: float | None = finite(None, gt=0, le=600_000,
                                      description="[ms] budget from receipt")

    @field_validator("frames", mode="before")
    @classmethod
    def _frame_count(cls, value: Any, info: ValidationInfo) -> Any:
        limits = (info.context or {}).get("limits", DEFAULT_LIMITS)
        if isinstance(value, list) and len(value) > limits.max_frames:
            raise ValueError(f"at most {limits.max_frames} frames allowed, got {len(value)}")
        return value

    @field_validator("aeb_prompt")
    @classmethod
    def _prompt_ok(cls, value: str, info: ValidationInfo) -> str:
        limits = (info.context or {}).get("limits", DEFAULT_LIMITS)
        if len(value) > limits.max_text_chars:
            raise ValueError(f"at most {limits.max_text_chars} characters allowed")
        return value


class Answers(StrictModel):
    scenario: str | None = None
    objects: str | None = None
    decision: str | None = None


class InferTimings(StrictModel):
    queue: float = Field(description="[ms] waiting for a batch")
    compute: float = Field(description="[ms] the batch's model time")


class InferResponse(StrictModel):
    """The MLLM's two outputs. The gateway brakes on the head: `brake_probability` at or above
    its `brake_threshold` (0.5) is emergency braking whatever `action` says; below it,
    `action` stands, except that an emergency braking the head does not back is an early
    warning (docs/gateway.md, "Head and answer")."""

    action: Action = Field(description="the decision answer's meta-action (Text Generation): "
                           "says whether to warn")
    brake_probability: float = Field(ge=0, le=1, description="the braking head on the <AEB> "
                                     "token's hidden state (the paper's BSG): says whether to "
                                     "brake, against the gateway's brake_threshold")
    answers: Answers
    model: str
    batch_size: int = Field(ge=1)
    timings_ms: InferTimings
