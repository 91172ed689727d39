"""Arbitration: the rule decision and the MLLM's verdict -> the final action. Pure, no I/O.

    from gateway.arbitration import ArbitrationConfig, Verdict, arbitrate
    final = arbitrate(rule_decision, Verdict(response, age_s=0.4), config=ArbitrationConfig())
    final.action, final.brake, final.brake_signal, final.source, final.reason

Imports only pydantic and `proto`, so a simulator can call it in-process.

The table (X = the rule's action, Y = the verdict's action, normal < early_warning <
emergency_braking):

    verdict                          final                    source
    none, or stale (age > fresh)     X                        rule
    X is emergency_braking with      emergency_braking        mllm(_cached) if Y agrees,
      contact <= hard_brake_floor_s                           else rule ("safety floor")
    Y == X (confirms)                X                        mllm / mllm_cached
    Y > X (escalates)                Y (X if not allowed)     mllm(_cached) / rule
    Y < X (de-escalates)             Y, if allowed and the    mllm(_cached) / rule
                                     verdict was shown a rule
                                     action >= X; else X

brake is true exactly when the final action is emergency_braking. brake_signal is the MLLM's
brake_probability when its verdict decided (source mllm / mllm_cached), else the rule's
action mapped through rule_signal_{normal,warning,emergency} (0.0 / 0.4 / 1.0 by default).

Freshness: a verdict is fresh while `0 <= age_s <= mllm_fresh_s`, where `age_s` is the stream
clock now (the request's timestamp) minus the timestamp of the newest frame the MLLM saw:
how old the world it describes is, however long the MLLM took.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from proto import Action, InferResponse, RuleDecision, Source

__all__ = ["SEVERITY", "ArbitrationConfig", "Final", "Verdict", "arbitrate", "is_fresh",
           "mllm_due", "rule_signal"]

SEVERITY: dict[Action, int] = {Action.NORMAL: 0, Action.EARLY_WARNING: 1,
                               Action.EMERGENCY_BRAKING: 2}


class ArbitrationConfig(BaseModel):
    """How far the MLLM may move the rule's decision (the gateway's settings reuse these)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hard_brake_floor_s: float = Field(1.0, ge=0,
                                      description="[s] a rule emergency brake with contact at "
                                      "most this far ahead stands whatever the MLLM says (its "
                                      "view is older than its latency); 0: the paper's pure "
                                      "behaviour")
    mllm_fresh_s: float = Field(3.0, gt=0,
                                description="[s] a verdict applies while the stream clock is at "
                                "most this past its window's newest frame: one trigger "
                                "interval (2.5 s) plus the paper's A100 decision latency")
    allow_escalation: bool = Field(True, description="the MLLM may raise the rule's action "
                                   "(the paper's occluded pedestrian)")
    allow_deescalation: bool = Field(True, description="the MLLM may lower the rule's action "
                                     "(the paper's face printed on a truck)")
    deescalate_unseen: bool = Field(False, description="let a verdict lower a rule action more "
                                    "severe than the one in the prompt it answered, or one "
                                    "raised for another critical agent")
    rule_signal_normal: float = Field(0.0, ge=0, le=1,
                                      description="brake_signal when the rule's normal stands")
    rule_signal_warning: float = Field(0.4, ge=0, le=1,
                                       description="brake_signal when the rule's early warning "
                                       "stands: below 0.5, so a 0.5 threshold agrees with "
                                       "brake=false")
    rule_signal_emergency: float = Field(1.0, ge=0, le=1,
                                         description="brake_signal when the rule's emergency "
                                         "brake stands")


@dataclass(frozen=True, slots=True)
class Verdict:
    """An MLLM answer as the arbitration sees it."""

    response: InferResponse
    age_s: float  # [s] stream clock now minus the newest frame the MLLM saw
    cached: bool = False  # an earlier request's call (source mllm_cached), not this one's
    judged_action: Action | None = None  # the rule action in the prompt it answered
    judged_agent_id: str | None = None  # the rule's critical agent in that prompt


@dataclass(frozen=True, slots=True)
class Final:
    """The arbitrated decision."""

    action: Action
    brake: bool
    brake_signal: float  # [0, 1]
    source: Source
    reason: str
    verdict_fresh: bool  # a verdict was given and fresh (it decided, or the rule overrode it)


CLOCK_SLACK_S = 1e-9  # [s] stream clocks summed from float steps land a hair short


def mllm_due(action: Action, last_call: float | None, timestamp: float,
             interval_s: float) -> bool:
    """When to ask the MLLM (the gateway's policy; the simulator's in-process dual decider
    uses the same): whenever the rules see a hazard, and otherwise once `interval_s` (stream
    clock) has passed since the stream's last call, so hazards the rules cannot see are
    still looked at."""
    return (action != Action.NORMAL or last_call is None
            or timestamp - last_call >= interval_s - CLOCK_SLACK_S)


def is_fresh(age_s: float, config: ArbitrationConfig) -> bool:
    """Whether a verdict of this age (stream clock) still applies."""
    return 0 <= age_s <= config.mllm_fresh_s


def rule_signal(action: Action, config: ArbitrationConfig) -> float:
    """brake_signal derived from a rule action."""
    return {Action.NORMAL: config.rule_signal_normal,
            Action.EARLY_WARNING: config.rule_signal_warning,
            Action.EMERGENCY_BRAKING: config.rule_signal_emergency}[action]


def _contact_s(rule: RuleDecision) -> float | None:
    """[s] the earliest predicted contact: the TTC, or the fired rule's infraction time."""
    times = [t for t in (rule.time_to_collision, rule.reason.infraction_time) if t is not None]
    return min(times) if times else None


def _from_rule(rule: RuleDecision, why: str, config: ArbitrationConfig,
               fresh: bool = True) -> Final:
    return Final(action=rule.action, brake=rule.action is Action.EMERGENCY_BRAKING,
                 brake_signal=rule_signal(rule.action, config), source=Source.RULE,
                 reason=why, verdict_fresh=fresh)


def arbitrate(rule: RuleDecision, verdict: Verdict | None = None, *,
              config: ArbitrationConfig | None = None) -> Final:
    """The final decision from the rule decision and an optional MLLM verdict (see the table)."""
    config = config or ArbitrationConfig()
    x = Action(rule.action)
    if verdict is None:
        return _from_rule(rule, f"rule: {x.value}, no MLLM verdict", config, fresh=False)
    if not is_fresh(verdict.age_s, config):
        return _from_rule(rule, f"rule: {x.value}, MLLM verdict stale "
                          f"({verdict.age_s:.2f} s old, fresh <= {config.mllm_fresh_s} s)", config,
                          fresh=False)
    y = Action(verdict.response.action)
    source = Source.MLLM_CACHED if verdict.cached else Source.MLLM
    word = "cached MLLM" if verdict.cached else "MLLM"

    def mllm_decides(why: str) -> Final:
        return Final(action=y, brake=y is Action.EMERGENCY_BRAKING,
                     brake_signal=float(verdict.response.brake_probability), source=source,
                     reason=why, verdict_fresh=True)

    contact = _contact_s(rule)
    if x is Action.EMERGENCY_BRAKING and contact is not None \
            and contact <= config.hard_brake_floor_s:
        if y is x:
            return mllm_decides(f"{word} confirms emergency_braking (contact in {contact:.2f} s)")
        return _from_rule(rule, f"safety floor: contact in {contact:.2f} s <= "
                          f"{config.hard_brake_floor_s} s, emergency_braking stands over the "
                          f"{word}'s {y.value}", config)
    if y is x:
        return mllm_decides(f"{word} confirms {x.value}")
    if SEVERITY[y] > SEVERITY[x]:
        if not config.allow_escalation:
            return _from_rule(rule, f"rule: {x.value}; {word} escalation to {y.value} disabled",
                              config)
        return mllm_decides(f"{word} escalates {x.value} -> {y.value}")
    if not config.allow_deescalation:
        return _from_rule(rule, f"rule: {x.value}; {word} de-escalation to {y.value} disabled",
                          config)
    judged = verdict.judged_action
    if not config.deescalate_unseen and judged is not None \
            and SEVERITY[Action(judged)] < SEVERITY[x]:
        return _from_rule(rule, f"rule: {x.value}; the {word} judged a {Action(judged).value} "
                          f"prompt and may not lower a worse one to {y.value}", config)
    if not config.deescalate_unseen and judged is not None \
            and verdict.judged_agent_id != rule.critical_agent_id:
        return _from_rule(rule, f"rule: {x.value} for {rule.critical_agent_id}; the {word} "
                          f"judged {verdict.judged_agent_id or 'no agent'} and may not lower it "
                          f"to {y.value}", config)
    return mllm_decides(f"{word} de-escalates {x.value} -> {y.value}")
