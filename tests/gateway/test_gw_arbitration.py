"""The arbitration table, case by case (gateway.arbitration is pure)."""

from __future__ import annotations

import itertools
import subprocess
import sys

import pytest
from gw_helpers import REPO, infer_response, rule_decision

from gateway.arbitration import (
    ArbitrationConfig,
    Basis,
    Verdict,
    arbitrate,
    arbitrate_with,
    rule_signal,
    verdict_action,
    verdict_may_move,
)
from gateway.config import GatewaySettings
from proto import Action, Source

N, W, E = "normal", "early_warning", "emergency_braking"
FLOOR = ArbitrationConfig(hard_brake_floor_s=1.0)  # a safety floor of 1.0 s


def agreeing(action: str) -> float:
    """A head probability that agrees with the answer at the default threshold (0.5)."""
    return 0.7 if action == E else 0.2


def verdict(action: str, p: float | None = None, *, age: float = 0.1, cached: bool = False,
            judged: str | None = None, agent: str | None = "veh-7") -> Verdict:
    p = agreeing(action) if p is None else p
    return Verdict(infer_response(action, p), age, cached=cached,
                   judged_action=None if judged is None else Action(judged),
                   judged_agent_id=agent)


# (rule action, rule ttc, verdict action, final action, source)
TABLE = [
    (N, None, N, N, Source.MLLM),  # confirms
    (W, 2.5, W, W, Source.MLLM),
    (E, 1.5, E, E, Source.MLLM),
    (N, None, W, W, Source.MLLM),  # escalates: the occluded pedestrian
    (N, None, E, E, Source.MLLM),
    (W, 2.5, E, E, Source.MLLM),
    (E, 1.5, N, N, Source.MLLM),  # de-escalates: the face printed on a truck
    (E, 1.5, W, W, Source.MLLM),
    (W, 2.5, N, N, Source.MLLM),
    (E, 0.8, N, E, Source.RULE),  # safety floor (contact 0.8 s <= 1.0 s)
    (E, 0.8, W, E, Source.RULE),
    (E, 0.8, E, E, Source.MLLM),  # floor, and the MLLM agrees
    (E, 1.0, N, E, Source.RULE),  # the floor is inclusive
]


@pytest.mark.parametrize(("rule_action", "ttc", "mllm_action", "final", "source"), TABLE)
def test_table(rule_action: str, ttc: float | None, mllm_action: str, final: str,
               source: Source) -> None:
    p = agreeing(mllm_action)
    out = arbitrate(rule_decision(rule_action, ttc), verdict(mllm_action, p), config=FLOOR)
    assert out.action == final
    assert out.source == source
    assert out.brake is (final == E)
    assert out.verdict_fresh and out.basis is Basis.AGREE and out.verdict_action == mllm_action
    if source is Source.MLLM:
        assert out.brake_signal == p
    else:
        assert out.brake_signal == 1.0
        assert "safety floor" in out.reason


def test_no_verdict_and_stale_verdict_leave_the_rule() -> None:
    for v in (None, verdict(N, age=3.01), verdict(N, age=-0.5)):
        out = arbitrate(rule_decision(E, 1.5), v)
        assert (out.action, out.source, out.brake, out.brake_signal) == (E, Source.RULE, True,
                                                                           1.0)
        assert not out.verdict_fresh
    assert arbitrate(rule_decision(E, 1.5), verdict(N, age=3.0)).action == N  # inclusive


def test_floor_zero_is_the_papers_pure_behaviour() -> None:
    out = arbitrate(rule_decision(E, 0.3), verdict(N, 0.05),
                    config=ArbitrationConfig(hard_brake_floor_s=0.0))
    assert (out.action, out.source, out.brake_signal) == (N, Source.MLLM, 0.05)


def test_floor_uses_the_infraction_time_without_a_ttc() -> None:
    decision = rule_decision(E, None).model_copy(
        update={"reason": rule_decision(E, 0.5).reason})
    assert arbitrate(decision, verdict(N), config=FLOOR).action == E


def test_cached_verdict_says_so() -> None:
    out = arbitrate(rule_decision(N), verdict(W, cached=True, age=1.2))
    assert (out.action, out.source) == (W, Source.MLLM_CACHED)
    assert "cached" in out.reason


def test_switches() -> None:
    no_up = ArbitrationConfig(allow_escalation=False)
    out = arbitrate(rule_decision(N), verdict(E, 0.9), config=no_up)
    assert (out.action, out.source, out.brake_signal) == (N, Source.RULE, 0.0)
    no_down = ArbitrationConfig(allow_deescalation=False)
    out = arbitrate(rule_decision(E, 1.5), verdict(N, 0.1), config=no_down)
    assert (out.action, out.source) == (E, Source.RULE)
    assert arbitrate(rule_decision(N), verdict(E), config=no_down).action == E


def test_a_verdict_may_not_lower_a_rule_action_worse_than_the_one_it_judged() -> None:
    rule = rule_decision(E, 1.5)
    out = arbitrate(rule, verdict(N, judged=W))
    assert (out.action, out.source) == (E, Source.RULE)
    assert arbitrate(rule, verdict(N, judged=E)).action == N
    assert arbitrate(rule, verdict(W, judged=N)).action == E  # W < E, judged N < E
    assert arbitrate(rule, verdict(N, judged=W),
                     config=ArbitrationConfig(deescalate_unseen=True)).action == N
    assert arbitrate(rule_decision(W, 2.5), verdict(E, judged=N)).action == E  # may escalate


def test_a_verdict_that_only_repeated_its_prompt_does_not_outlast_the_rule() -> None:
    """The held stop: the rule's brake, echoed by the MLLM, ends when the rule's ends."""
    out = arbitrate(rule_decision(N), verdict(E, cached=True, judged=E))
    assert (out.action, out.source, out.unused) == (N, Source.RULE, "prompt_echo")
    assert "only repeated" in out.reason
    assert arbitrate(rule_decision(W, 2.5), verdict(E, judged=E)).unused == "prompt_echo"
    assert arbitrate(rule_decision(N), verdict(W, judged=E)).action == N  # W < judged E
    # a verdict that raised its prompt saw what the rule did not: it escalates
    out = arbitrate(rule_decision(N), verdict(E, cached=True, judged=N))
    assert (out.action, out.source, out.unused) == (E, Source.MLLM_CACHED, None)
    assert arbitrate(rule_decision(N), verdict(E, judged=W)).action == E
    assert arbitrate(rule_decision(N), verdict(E)).action == E  # no prompt known: as before
    echoes = ArbitrationConfig(escalate_echoes=True)
    assert arbitrate(rule_decision(N), verdict(E, judged=E), config=echoes).action == E


def test_the_newest_verdict_that_judged_the_rules_action_may_lower_it() -> None:
    """The phantom that flickers between warning and emergency braking: the newest verdict
    answered the warning; an older fresh one answered the emergency brake."""
    rule = rule_decision(E, 1.5)
    newest = verdict(N, cached=True, age=0.3, judged=W)
    older = verdict(N, cached=True, age=1.1, judged=E)
    final, used = arbitrate_with(rule, newest, older)
    assert (final.action, final.source, used) == (N, Source.MLLM_CACHED, older)
    assert "the newest verdict that judged emergency_braking" in final.reason
    # without one, or with one that judged less, or one that may not decide: the newest's
    # refusal stands
    for judging in (None, verdict(N, age=1.1, judged=W), verdict(N, age=3.5, judged=E),
                    verdict(N, age=1.1, judged=E, agent="ped-1")):
        final, used = arbitrate_with(rule, newest, judging)
        assert (final.action, final.unused, used) == (E, "judged_milder_prompt", newest)
    # only when the newest may not lower it for that reason
    final, used = arbitrate_with(rule, verdict(E, judged=W), older)
    assert (final.action, final.source, used.judged_action) == (E, Source.MLLM, Action(W))
    final, used = arbitrate_with(rule_decision(E, 0.8), newest, older, config=FLOOR)
    assert (final.action, final.unused, used) == (E, "safety_floor", newest)


def test_a_verdict_about_another_agent_may_not_lower_a_new_brake() -> None:
    """The review's case: a verdict cached for the car ahead must not cancel the brake the
    rules raise a moment later for a pedestrian (a different critical agent)."""
    rule = rule_decision(E, 1.6)  # critical agent veh-7
    other = arbitrate(rule, verdict(N, cached=True, judged=E, agent="ped-1"))
    assert (other.action, other.source) == (E, Source.RULE)
    assert "judged ped-1" in other.reason
    same = arbitrate(rule, verdict(N, cached=True, judged=E, agent="veh-7"))
    assert (same.action, same.source) == (N, Source.MLLM_CACHED)
    assert arbitrate(rule, verdict(N, judged=E, agent="ped-1"),
                     config=ArbitrationConfig(deescalate_unseen=True)).action == N
    # escalation needs no such match
    assert arbitrate(rule_decision(W, 2.5), verdict(E, judged=N, agent=None)).action == E


def test_rule_signal_mapping() -> None:
    config = ArbitrationConfig()
    assert [rule_signal(Action(a), config) for a in (N, W, E)] == [0.0, 0.4, 1.0]
    out = arbitrate(rule_decision(W, 2.5), None)
    assert (out.brake, out.brake_signal) == (False, 0.4)


def test_arbitration_imports_without_web_or_torch() -> None:
    code = ("import sys, gateway.arbitration, gateway.config; "
            "bad = [m for m in ('httpx', 'fastapi', 'uvicorn', 'torch', 'transformers') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_gateway_runs_without_torch() -> None:
    code = """
import sys
sys.modules["torch"] = None          # any import of torch or transformers now fails
sys.modules["transformers"] = None
from fastapi.testclient import TestClient
from cli.up import CURL_BODY
from gateway import GatewaySettings, create_app
settings = GatewaySettings(rule_url="http://127.0.0.1:9", mllm_url="", log_path="")
with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
    answer = client.post("/v1/decide", json=CURL_BODY).json()
assert answer["fallback_reason"] == "rule_service_unavailable", answer
assert answer["action"] == "emergency_braking", answer
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0 and "ok" in done.stdout, done.stdout + done.stderr


def test_mllm_is_due_on_hazards_and_every_interval_on_a_float_stream_clock() -> None:
    from gateway.arbitration import mllm_due

    assert mllm_due(N, None, 0.0, 2.5)  # a stream's first frame
    assert mllm_due(W, 10.0, 10.05, 2.5) and mllm_due(E, 10.0, 10.05, 2.5)
    assert not mllm_due(N, 1.0, 3.4, 2.5)
    clock = 1.0
    for _ in range(50):  # 50 frames of 0.05 s: 3.4999999999999956, a hair short of 3.5
        clock += 0.05
    assert clock < 3.5 and mllm_due(N, 1.0, clock, 2.5)


# The MLLM's two outputs: the braking head (p against brake_threshold) and the answer's
# meta-action. (answer, p, the verdict's action, which output made it)
HEAD_AND_ANSWER = [
    (N, 0.7, E, Basis.HEAD_BRAKES),  # the head brakes over a calm answer
    (W, 0.7, E, Basis.HEAD_BRAKES),
    (E, 0.7, E, Basis.AGREE),
    (N, 0.2, N, Basis.AGREE),
    (W, 0.2, W, Basis.AGREE),
    (E, 0.2, W, Basis.HEAD_WITHHOLDS),  # the answer brakes, the head does not: a warning
]


@pytest.mark.parametrize(("answer", "p", "action", "basis"), HEAD_AND_ANSWER)
def test_the_head_brakes_and_the_answer_warns(answer: str, p: float, action: str,
                                              basis: Basis) -> None:
    assert verdict_action(infer_response(answer, p), 0.5)[:2] == (action, basis)
    # under a calm rule the verdict decides: brake and brake_signal both follow the head
    out = arbitrate(rule_decision(N), verdict(answer, p))
    assert (out.action, out.source, out.basis) == (action, Source.MLLM, basis)
    assert out.brake is (p >= 0.5) and out.brake_signal == p
    said = {Basis.HEAD_BRAKES: f"brakes over the answer's {answer}",
            Basis.HEAD_WITHHOLDS: "withholds the answer's emergency_braking",
            Basis.AGREE: "answer agree" if answer == E else f"answer {answer}"}[basis]
    assert said in out.reason and f"head {p:.2f}" in out.reason, out.reason


def test_the_threshold_is_reached_at_equality_and_is_a_setting() -> None:
    assert verdict_action(infer_response(N, 0.5), 0.5)[0] == E
    assert verdict_action(infer_response(N, 0.4999), 0.5)[0] == N
    strict = ArbitrationConfig(brake_threshold=0.8, rule_signal_warning=0.4)
    assert arbitrate(rule_decision(N), verdict(N, 0.7), config=strict).action == N
    assert arbitrate(rule_decision(N), verdict(N, 0.8), config=strict).action == E
    settings = GatewaySettings(log_path=None, brake_threshold=0.8)
    assert settings.arbitration.brake_threshold == 0.8


def test_a_split_verdict_never_lowers_the_rule() -> None:
    """Rule and answer say emergency braking, the head alone does not: the brake stands
    (whatever the floor), and it is said why."""
    out = arbitrate(rule_decision(E, 1.5), verdict(E, 0.2, judged=E),
                    config=ArbitrationConfig(hard_brake_floor_s=0.0))
    assert (out.action, out.source, out.brake, out.brake_signal) == (E, Source.RULE, True, 1.0)
    assert (out.verdict_action, out.basis) == (W, Basis.HEAD_WITHHOLDS)
    assert "disagree" in out.reason and "withholds" in out.reason
    # the same verdict raises a calm rule to a warning, and confirms a rule warning
    assert arbitrate(rule_decision(N), verdict(E, 0.2)).action == W
    assert arbitrate(rule_decision(W, 2.5), verdict(E, 0.2)).source == Source.MLLM
    # with the outputs agreeing, the same rule brake is lowered (the face on the truck)
    assert arbitrate(rule_decision(E, 1.5), verdict(W, 0.2, judged=E)).action == W


def test_head_brakes_confirms_a_rule_brake_under_the_floor() -> None:
    out = arbitrate(rule_decision(E, 0.8), verdict(N, 0.9), config=FLOOR)
    assert (out.action, out.source, out.basis) == (E, Source.MLLM, Basis.HEAD_BRAKES)
    assert "confirms" in out.reason and "answer's normal" in out.reason


@pytest.mark.parametrize("bad", [{"brake_threshold": 0.4}, {"brake_threshold": 0.3},
                                 {"rule_signal_emergency": 0.45},
                                 {"rule_signal_normal": 0.6, "rule_signal_warning": 0.6}])
def test_rule_signals_stay_on_their_side_of_the_threshold(bad: dict) -> None:
    """brake is always brake_signal >= brake_threshold: settings that break it are refused."""
    with pytest.raises(ValueError, match="brake_threshold"):
        ArbitrationConfig(**bad)
    with pytest.raises(ValueError, match="brake_threshold"):
        GatewaySettings(log_path=None, **bad)


CONFIGS = [ArbitrationConfig(**dict(zip(
    ("allow_escalation", "allow_deescalation", "escalate_echoes", "deescalate_unseen"), flags,
    strict=True)))
    for flags in itertools.product((True, False), repeat=4)] + [FLOOR]


@pytest.mark.parametrize("config", CONFIGS, ids=range(len(CONFIGS)))
def test_a_verdict_may_move_the_action_exactly_when_one_of_them_does(
        config: ArbitrationConfig) -> None:
    """`verdict_may_move` against `arbitrate` itself: for every rule decision (each action,
    inside and outside the floor), every prompt (each judged action or none, for the rule's
    critical agent or another) and every verdict the MLLM can give (each answer, its head
    agreeing or not), it is true exactly when some verdict ends in another action."""
    rules = [rule_decision(N), rule_decision(W, 2.5), rule_decision(E, 1.5),
             rule_decision(E, 0.8)]
    for rule, judged, agent in itertools.product(rules, (None, N, W, E), ("veh-7", "veh-9")):
        moved = {arbitrate(rule, verdict(answer, p, judged=judged, agent=agent),
                           config=config).action
                 for answer in (N, W, E) for p in (0.2, 0.7)} - {Action(rule.action)}
        may = verdict_may_move(rule, None if judged is None else Action(judged), agent,
                               config=config)
        assert may == bool(moved), (rule.action, rule.time_to_collision, judged, agent)
