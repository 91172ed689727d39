"""Gateway messages (`POST /v1/decide`)."""

from __future__ import annotations

from enum import StrEnum

from pydantic import Field

from .common import Action, StrictModel, finite
from .images import Frame
from .mllm import InferResponse
from .rule import RuleDecision
from .scene import Scene

__all__ = ["DecideRequest", "DecideResponse", "DecideTimings", "FallbackReason", "Source"]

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
    MLLM_UNAVAILABLE = "mllm_unavailable"  # refused, 503 without Retry-After; or breaker open
    OUT_OF_ORDER = "out_of_order"  # behind its stream's clock: the MLLM is not asked for it
    RULE_SERVICE_UNAVAILABLE = "rule_service_unavailable"


class DecideRequest(StrictModel):
    stream_id: str = Field(min_length=1, max_length=128)
    timestamp: float = finite(ge=0, description="[s] stream clock")
    scene: Scene
    frame: Frame | None = Field(None, min_length=1, description="base64 JPEG or PNG, whole "
                                "(proto/images.py says what is checked)")
    budget_ms: float | None = finite(None, gt=0, le=60_000,
                                    description="[ms] answer within this; default: gateway's")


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
