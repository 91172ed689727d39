"""Arbitration: the rule decision and the MLLM's verdict -> the final action. Pure, no I/O.

    from gateway.arbitration import ArbitrationConfig, Verdict, arbitrate
    final = arbitrate(rule_decision, Verdict(response, age_s=0.4), config=ArbitrationConfig())
    final.action, final.brake, final.brake_signal, final.source, final.reason

Imports only pydantic and `proto`, so a simulator can call it in-process.

The verdict's action Y (`verdict_action`) comes from the MLLM's two outputs: its braking head
(the paper's BSG, `brake_probability`) brakes when it reaches `brake_threshold`; its answer's
meta-action (`action`) says whether to warn. When they disagree (H: the head brakes):

    answer              H (p >= threshold)              not H (p < threshold)
    normal              emergency_braking (head_brakes) normal (agree)
    early_warning       emergency_braking (head_brakes) early_warning (agree)
    emergency_braking   emergency_braking (agree)       early_warning (head_withholds)

Only the head brakes (the paper's braking signal, the output its precision and recall
measure); an answer of emergency braking that the head does not back is kept as a warning,
not dropped. A verdict whose outputs disagree may raise the rule's action but never lower it
(`head_withholds` under a rule emergency brake: the rule and the answer both say brake).

The table (X = the rule's action, Y = the verdict's action, normal < early_warning <
emergency_braking):

    verdict                          final                    source
    none, or stale (age > fresh)     X                        rule
    X is emergency_braking with      emergency_braking        mllm(_cached) if Y agrees,
      contact <= hard_brake_floor_s                           else rule ("safety floor")
    Y == X (confirms)                X                        mllm / mllm_cached
    Y > X (escalates)                Y, if allowed and Y goes mllm(_cached) / rule
                                     beyond the prompt it
                                     judged; else X
    Y < X (de-escalates)             Y, if allowed, the       mllm(_cached) / rule
                                     verdict's outputs agree
                                     and it was shown a rule
                                     action >= X; else X

A verdict that only repeated its prompt (Y no worse than the rule action it judged) adds
nothing the rule did not know: once the rule has lowered that action, the rule's newer view
stands (`prompt_echo`), so an echoed brake does not outlast the rule's own by the verdict's
freshness. A verdict that raised its prompt (the MLLM saw what the rule could not) escalates.

brake is true exactly when the final action is emergency_braking. brake_signal is the MLLM's
brake_probability when its verdict decided (source mllm / mllm_cached), else the rule's
action mapped through rule_signal_{normal,warning,emergency} (0.0 / 0.4 / 1.0 by default);
the configuration keeps the rule's signals on the right side of the threshold, so brake is
always `brake_signal >= brake_threshold`.

Freshness: a verdict is fresh while `0 <= age_s <= mllm_fresh_s`, where `age_s` is the stream
clock now (the request's timestamp) minus the timestamp of the newest frame the MLLM saw:
how old the world it describes is, however long the MLLM took.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field, model_validator

from proto import Action, InferResponse, RuleDecision, Source

__all__ = ["SEVERITY", "ArbitrationConfig", "Basis", "Final", "Verdict", "arbitrate",
           "arbitrate_with", "is_fresh", "mllm_due", "rule_signal", "signal_problem",
           "verdict_action", "verdict_may_move"]

SEVERITY: dict[Action, int] = {Action.NORMAL: 0, Action.EARLY_WARNING: 1,
                               Action.EMERGENCY_BRAKING: 2}


class ArbitrationConfig(BaseModel):
    """How far the MLLM may move the rule's decision (the gateway's settings reuse these)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hard_brake_floor_s: float = Field(0.0, ge=0,
                                      description="[s] a rule emergency brake with contact at "
                                      "most this far ahead stands whatever the MLLM says (its "
                                      "view is older than its latency); 0: none, the paper's "
                                      "behaviour (a verdict still lowers only a brake it was "
                                      "shown)")
    mllm_fresh_s: float = Field(3.0, gt=0,
                                description="[s] a verdict applies while the stream clock is at "
                                "most this past its window's newest frame: one trigger "
                                "interval (2.5 s) plus the paper's A100 decision latency")
    allow_escalation: bool = Field(True, description="the MLLM may raise the rule's action "
                                   "(the paper's occluded pedestrian)")
    allow_deescalation: bool = Field(True, description="the MLLM may lower the rule's action "
                                     "(the paper's face printed on a truck)")
    escalate_echoes: bool = Field(False, description="let a verdict that only repeated the "
                                  "rule action in its prompt hold that action after the rule "
                                  "has lowered it (an echoed brake outlasting the rule's own)")
    deescalate_unseen: bool = Field(False, description="let a verdict lower a rule action more "
                                    "severe than the one in the prompt it answered, or one "
                                    "raised for another critical agent")
    rule_signal_normal: float = Field(0.0, ge=0, le=1,
                                      description="brake_signal when the rule's normal stands")
    rule_signal_warning: float = Field(0.4, ge=0, le=1,
                                       description="brake_signal when the rule's early warning "
                                       "stands: below brake_threshold, so the signal agrees "
                                       "with brake=false")
    rule_signal_emergency: float = Field(1.0, ge=0, le=1,
                                         description="brake_signal when the rule's emergency "
                                         "brake stands")
    brake_threshold: float = Field(0.5, gt=0, le=1,
                                   description="the MLLM brakes when its braking head's "
                                   "brake_probability (the paper's BSG) reaches this, whatever "
                                   "its answer's meta-action says; below it, an answer of "
                                   "emergency braking is an early warning")

    @model_validator(mode="after")
    def _signals_match_the_threshold(self) -> ArbitrationConfig:
        problem = signal_problem(self.rule_signal_normal, self.rule_signal_warning,
                                 self.rule_signal_emergency, self.brake_threshold)
        if problem:
            raise ValueError(problem)
        return self


def signal_problem(normal: float, warning: float, emergency: float,
                   threshold: float) -> str | None:
    """Why these rule signals and this threshold would let brake and brake_signal disagree
    (None if they cannot)."""
    for name, value in (("rule_signal_normal", normal), ("rule_signal_warning", warning)):
        if value >= threshold:
            return (f"{name} ({value}) must be below brake_threshold ({threshold}): a rule "
                    "decision that does not brake must not signal braking")
    if emergency < threshold:
        return f"rule_signal_emergency ({emergency}) must reach brake_threshold ({threshold})"
    return None


class Basis(StrEnum):
    """Which of the MLLM's two outputs made its verdict's action (the module's 2x3 table)."""

    AGREE = "agree"  # the head and the answer say the same
    HEAD_BRAKES = "head_brakes"  # the head reached the threshold over an answer that warns less
    HEAD_WITHHOLDS = "head_withholds"  # the answer says brake, the head does not: a warning


def verdict_action(response: InferResponse, threshold: float) -> tuple[Action, Basis, str]:
    """The verdict's action from the braking head and the answer (the 2x3 table), which
    output decided, and that in words."""
    answer = Action(response.action)
    p = float(response.brake_probability)
    if p >= threshold:
        if answer is Action.EMERGENCY_BRAKING:
            return answer, Basis.AGREE, f"head {p:.2f} >= {threshold} and answer agree"
        return (Action.EMERGENCY_BRAKING, Basis.HEAD_BRAKES,
                f"head {p:.2f} >= {threshold} brakes over the answer's {answer.value}")
    if answer is Action.EMERGENCY_BRAKING:
        return (Action.EARLY_WARNING, Basis.HEAD_WITHHOLDS,
                f"head {p:.2f} < {threshold} withholds the answer's emergency_braking: "
                "early_warning")
    return answer, Basis.AGREE, f"answer {answer.value}, head {p:.2f} < {threshold}"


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
    verdict_action: Action | None = None  # Y, the verdict's action, when it was fresh
    basis: Basis | None = None  # which MLLM output made Y
    # why a given verdict did not decide (None: it decided, or there was none): stale,
    # safety_floor, escalation_disabled, prompt_echo, deescalation_disabled, split_verdict,
    # judged_milder_prompt, judged_other_agent
    unused: str | None = None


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
               fresh: bool = True, y: Action | None = None, basis: Basis | None = None,
               unused: str | None = None) -> Final:
    return Final(action=rule.action, brake=rule.action is Action.EMERGENCY_BRAKING,
                 brake_signal=rule_signal(rule.action, config), source=Source.RULE,
                 reason=why, verdict_fresh=fresh, verdict_action=y, basis=basis,
                 unused=unused)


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
                          fresh=False, unused="stale")
    y, basis, outputs = verdict_action(verdict.response, config.brake_threshold)
    source = Source.MLLM_CACHED if verdict.cached else Source.MLLM
    word = "cached MLLM" if verdict.cached else "MLLM"

    def mllm_decides(why: str) -> Final:
        return Final(action=y, brake=y is Action.EMERGENCY_BRAKING,
                     brake_signal=float(verdict.response.brake_probability), source=source,
                     reason=f"{why} ({outputs})", verdict_fresh=True, verdict_action=y,
                     basis=basis)

    def rule_stands(why: str, unused: str) -> Final:
        return _from_rule(rule, f"{why} ({outputs})", config, y=y, basis=basis, unused=unused)

    contact = _contact_s(rule)
    if x is Action.EMERGENCY_BRAKING and contact is not None \
            and contact <= config.hard_brake_floor_s:
        if y is x:
            return mllm_decides(f"{word} confirms emergency_braking (contact in {contact:.2f} s)")
        return rule_stands(f"safety floor: contact in {contact:.2f} s <= "
                           f"{config.hard_brake_floor_s} s, emergency_braking stands over the "
                           f"{word}'s {y.value}", "safety_floor")
    if y is x:
        return mllm_decides(f"{word} confirms {x.value}")
    if SEVERITY[y] > SEVERITY[x]:
        if not config.allow_escalation:
            return rule_stands(f"rule: {x.value}; {word} escalation to {y.value} disabled",
                               "escalation_disabled")
        judged = verdict.judged_action
        if not config.escalate_echoes and judged is not None \
                and SEVERITY[y] <= SEVERITY[Action(judged)]:
            return rule_stands(f"rule: {x.value}; the {word} only repeated its prompt's "
                               f"{Action(judged).value}, which the rule has since lowered",
                               "prompt_echo")
        return mllm_decides(f"{word} escalates {x.value} -> {y.value}")
    if not config.allow_deescalation:
        return rule_stands(f"rule: {x.value}; {word} de-escalation to {y.value} disabled",
                           "deescalation_disabled")
    if basis is not Basis.AGREE:
        return rule_stands(f"rule: {x.value}; the {word}'s head and answer disagree, and a "
                           f"split verdict may not lower it to {y.value}", "split_verdict")
    judged = verdict.judged_action
    if not config.deescalate_unseen and judged is not None \
            and SEVERITY[Action(judged)] < SEVERITY[x]:
        return rule_stands(f"rule: {x.value}; the {word} judged a {Action(judged).value} "
                           f"prompt and may not lower a worse one to {y.value}",
                           "judged_milder_prompt")
    if not config.deescalate_unseen and judged is not None \
            and verdict.judged_agent_id != rule.critical_agent_id:
        return rule_stands(f"rule: {x.value} for {rule.critical_agent_id}; the {word} "
                           f"judged {verdict.judged_agent_id or 'no agent'} and may not lower it "
                           f"to {y.value}", "judged_other_agent")
    return mllm_decides(f"{word} de-escalates {x.value} -> {y.value}")


def verdict_may_move(rule: RuleDecision, judged_action: Action | None,
                     judged_agent_id: str | None, *,
                     config: ArbitrationConfig | None = None) -> bool:
    """Whether some fresh verdict over a prompt that judged `judged_action` (for the
    critical agent `judged_agent_id`) could make `arbitrate`'s action other than the rule's:
    what makes waiting for a running call worth anything. Not under the safety floor; an
    escalation needs room above the rule's action (and, unless `escalate_echoes`, above the
    judged one); a de-escalation needs the prompt to have shown that action for that agent
    (unless `deescalate_unseen`)."""
    config = config or ArbitrationConfig()
    x = SEVERITY[Action(rule.action)]
    top = SEVERITY[Action.EMERGENCY_BRAKING]
    judged = None if judged_action is None else SEVERITY[Action(judged_action)]
    contact = _contact_s(rule)
    if x == top and contact is not None and contact <= config.hard_brake_floor_s:
        return False
    if x < top and config.allow_escalation \
            and (config.escalate_echoes or judged is None or judged < top):
        return True
    return x > 0 and config.allow_deescalation \
        and (config.deescalate_unseen or judged is None
             or (judged >= x and judged_agent_id == rule.critical_agent_id))


def arbitrate_with(rule: RuleDecision, newest: Verdict | None, judging: Verdict | None = None,
                   *, config: ArbitrationConfig | None = None) -> tuple[Final, Verdict | None]:
    """(final, the verdict it considered): `arbitrate` with the stream's newest verdict, or,
    when that one may not lower the rule's action because it answered a milder prompt, with
    `judging`, the stream's newest verdict that answered a prompt with at least the rule's
    action (it was shown what the rule says now). Without it a rule that flickers between
    warning and emergency braking on a phantom would have each new brake stand until a call
    made during it answers."""
    config = config or ArbitrationConfig()
    final = arbitrate(rule, newest, config=config)
    if final.unused != "judged_milder_prompt" or judging is None or judging is newest:
        return final, newest
    if judging.judged_action is None \
            or SEVERITY[Action(judging.judged_action)] < SEVERITY[Action(rule.action)]:
        return final, newest
    other = arbitrate(rule, judging, config=config)
    if other.source is Source.RULE:
        return final, newest
    return replace(other, reason=f"{other.reason}; the newest verdict that judged "
                   f"{Action(judging.judged_action).value}"), judging
