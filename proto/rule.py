"""The rule decision: what the rule-based AEB answers."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .common import Action, StrictModel

__all__ = ["Reason", "RuleDecision"]

Rule = Literal["collision", "ttc", "warning_ttc", "drivable_area", "none"]


class Reason(StrictModel):
    """Why the decision is what it is: which rule fired, for which agent, when."""

    rule: Rule = Field(description="collision: the planned footprints overlap; ttc: TTC_t below "
                       "the threshold; warning_ttc: TTC_t below the warning TTC; drivable_area: "
                       "the plan leaves the drivable area; none: nothing fired")
    agent_id: str | None = None
    step_time: float | None = Field(None, description="[s] rollout step at which the rule fired")
    infraction_time: float | None = Field(
        None, description="[s] when the predicted contact happens (step_time + TTC_t for ttc)")
    ttc: float | None = Field(None, description="[s] TTC_t at step_time (ttc rules)")


class RuleDecision(StrictModel):
    action: Action
    brake: bool = Field(description="true exactly when action is emergency_braking")
    time_to_collision: float | None = Field(
        description="[s] earliest contact of the ego, following its plan, with an agent")
    trigger_times: list[float] = Field(description="[s] steps at which Algorithm 1 triggered")
    critical_agent_id: str | None
    aeb_prompt: str
    compute_ms: float
    reason: Reason
    policy: Literal["paper", "graded"]
    drivable_area_exit_time: float | None = Field(
        None, description="[s] first step whose ego footprint leaves the drivable area")
