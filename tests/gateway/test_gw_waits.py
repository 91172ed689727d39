"""When a request waits for an MLLM call, and what its answer says when it does not: the
decide core on a simulated clock (sim.clock), so a 1.21 s MLLM and a hung one cost no wall
time and every wait is exact."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from gw_helpers import FRAME, FakeMllm, FakeRule, rule_decision, scene

from gateway.clients import LocalRuleClient
from gateway.config import GatewaySettings
from gateway.decision_log import DecisionLog, read_log
from gateway.service import DecideService
from proto import DecideRequest, DecideResponse, FallbackReason, Source
from sim.clock import SimClock, SimLoop

TICK = 0.05  # [s] a 20 Hz AD stack
JETSON_TRT_S = 1.21  # [s] the paper's decision-only latency on Jetson Orin with TensorRT


class Gateway:
    """A DecideService on a simulated clock; `decide` runs a request at its timestamp."""

    def __init__(self, mllm: Any, *, rule: Any = None, log: DecisionLog | None = None,
                 **settings: Any) -> None:
        self.clock = SimClock()
        self.loop = SimLoop(self.clock)
        self.service = DecideService(GatewaySettings(log_path=None, **settings),
                                     rule=rule or LocalRuleClient(),
                                     local_rule=LocalRuleClient(), mllm=mllm, log=log,
                                     clock=self.clock)

    def decide(self, stream: str, t: float, *, ahead_m: float | None = None,
               budget_ms: float = 50.0) -> DecideResponse:
        self.loop.run_until_idle(t)
        request = DecideRequest(stream_id=stream, timestamp=t, scene=scene(ahead_m),
                                frame=FRAME, budget_ms=budget_ms)
        return self.loop.run_until_complete(self.service.decide(request))

    def sample(self, name: str, **labels: str) -> float | None:
        return self.service.metrics.registry.get_sample_value(name, labels)

    def close(self) -> None:
        try:
            self.loop.run_until_complete(self.service.aclose())
        finally:
            self.loop.close()


@pytest.fixture
def gateways() -> Iterator[list[Gateway]]:
    made: list[Gateway] = []
    yield made
    for gateway in made:
        gateway.close()


def ticks(seconds: float) -> list[float]:
    return [round(i * TICK, 6) for i in range(round(seconds / TICK))]


def test_a_slow_answering_mllm_is_not_waited_for_and_its_verdicts_serve_later(
        gateways: list[Gateway], tmp_path: Path) -> None:
    """The paper's 1.21 s MLLM, a stream closing on a stopped car (the rules brake, so every
    request wants the MLLM): after the first call (nothing measured yet) no request waits;
    they answer at once with the rule's brake and mllm_pending, and once a verdict is in,
    the stream's requests use it while fresh. Slow is not unavailable: the breaker stays
    closed."""
    log = DecisionLog(tmp_path / "d.jsonl")
    gw = Gateway(FakeMllm("emergency_braking", p=0.9, delay_s=JETSON_TRT_S), log=log)
    gateways.append(gw)
    outs = [gw.decide("car", t, ahead_m=15.0) for t in ticks(6.0)]

    waited = [o for o in outs if o.timings_ms.mllm is not None]
    assert len(waited) == 1 and outs[0] is waited[0]  # the first call, nothing known yet
    assert waited[0].timings_ms.mllm == 45.0  # its budget less the margin, then pending
    assert all(o.timings_ms.total == 0.0 for o in outs[1:])  # at once (simulated time)
    reasons = Counter(o.fallback_reason for o in outs)
    assert set(reasons) <= {FallbackReason.MLLM_PENDING, None}
    assert all(o.action == "emergency_braking" and o.brake for o in outs)
    # before the first verdict lands the rule decides; after it, the cached verdicts
    first_verdict = next(i for i, o in enumerate(outs) if o.source != Source.RULE)
    assert first_verdict * TICK == pytest.approx(1.25)  # the first tick after 1.21 s
    assert {o.source for o in outs[first_verdict:]} == {Source.MLLM_CACHED}
    assert all(o.mllm_age_s is not None and o.mllm_age_s <= 3.0 for o in outs[first_verdict:])

    assert gw.service.replicas[0].breaker.state == 0
    assert gw.sample("dual_aeb_gateway_mllm_calls_total", outcome="ok") >= 4
    assert gw.sample("dual_aeb_gateway_mllm_latency_estimate_seconds",
                     upstream="mllm-0") == pytest.approx(JETSON_TRT_S)
    assert gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="late") == 1
    assert gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="skipped") \
        == reasons[FallbackReason.MLLM_PENDING] - 1
    assert gw.sample("dual_aeb_gateway_fallbacks_total", reason="mllm_unavailable") == 0
    log.flush()
    waits = Counter(r["mllm_wait"] for r in read_log(tmp_path / "d.jsonl"))
    assert waits["late"] == 1 and waits["skipped"] == reasons[FallbackReason.MLLM_PENDING] - 1


def test_a_clear_stream_sends_its_interval_call_without_waiting(
        gateways: list[Gateway]) -> None:
    """Rules normal: a call every mllm_interval_s; once the MLLM is known to take 1.21 s, the
    request that sends it answers at once (mllm_pending, the cached verdict still applying)."""
    gw = Gateway(FakeMllm("normal", p=0.05, delay_s=JETSON_TRT_S))
    gateways.append(gw)
    outs = {t: gw.decide("clear", t) for t in ticks(8.0)}
    senders = [outs[t] for t in (2.5, 5.0, 7.5)]
    assert all(o.timings_ms.mllm is None and o.timings_ms.total == 0.0 for o in senders)
    assert all((o.source, o.fallback_reason) == (Source.MLLM_CACHED, FallbackReason.MLLM_PENDING)
               for o in senders)
    assert outs[2.55].fallback_reason is None  # not due: no reason to give


def test_a_hung_mllm_is_waited_for_once(gateways: list[Gateway]) -> None:
    """It accepts calls and never answers: 40 decisions on two streams (every other one with
    the rules braking). Only the first request waits; the calls run out their own deadline
    (mllm_timeout: failures), and once enough have, the breaker opens (mllm_unavailable)."""
    gw = Gateway(FakeMllm("normal", delay_s=3600.0), breaker_failures=2)
    gateways.append(gw)
    outs = []
    for i, t in enumerate(ticks(2.0)):
        outs.append(gw.decide("hazard" if i % 2 == 0 else "clear", t,
                              ahead_m=15.0 if i % 2 == 0 else None))
    assert len(outs) == 40
    assert [o.timings_ms.mllm for o in outs if o.timings_ms.mllm is not None] == [45.0]
    assert all(o.timings_ms.total == 0.0 for o in outs[1:])
    assert {o.fallback_reason for o in outs} <= {FallbackReason.MLLM_PENDING, None}
    assert all(o.source == Source.RULE for o in outs)
    assert [o.action for o in outs[::2]] == ["emergency_braking"] * 20
    assert gw.service.replicas[0].breaker.state == 0  # nothing has failed yet: calls are out

    later = [gw.decide("hazard", t, ahead_m=15.0) for t in ticks(10.0)[40:]]
    assert all(o.timings_ms.mllm is None for o in later)
    assert gw.sample("dual_aeb_gateway_mllm_calls_total", outcome="timeout") >= 2
    assert gw.service.replicas[0].breaker.state == 2
    assert later[-1].fallback_reason == FallbackReason.MLLM_UNAVAILABLE
    assert gw.sample("dual_aeb_gateway_mllm_latency_estimate_seconds",
                     upstream="mllm-0") >= 4.0


def test_a_fast_mllm_is_still_waited_for(gateways: list[Gateway]) -> None:
    """10 ms: every request that sends a call waits for it and its verdict decides."""
    gw = Gateway(FakeMllm("emergency_braking", p=0.9, delay_s=0.01))
    gateways.append(gw)
    outs = [gw.decide("car", t, ahead_m=15.0) for t in ticks(1.0)]
    assert all(o.source == Source.MLLM and o.fallback_reason is None for o in outs)
    assert {o.timings_ms.mllm for o in outs} == {10.0}
    assert gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="answered") == len(outs)


def test_an_mllm_that_turns_slow_is_waited_for_once_more(gateways: list[Gateway]) -> None:
    """Measured at 10 ms, then 1.21 s: the request whose call outlives its wait teaches the
    gateway; later calls are not waited for although the window still says 10 ms."""
    mllm = FakeMllm("normal", p=0.05, delay_s=0.01)
    gw = Gateway(mllm)
    gateways.append(gw)
    for i in range(3):  # three streams, three 10 ms calls
        assert gw.decide(f"car-{i}", 0.0, ahead_m=15.0).source == Source.MLLM
    mllm.delay_s = JETSON_TRT_S
    outs = [gw.decide(f"car-{i}", 3.5, ahead_m=15.0) for i in range(3)]  # verdicts stale
    assert [o.timings_ms.mllm for o in outs] == [45.0, None, None]
    assert {o.fallback_reason for o in outs} == {FallbackReason.MLLM_PENDING}
    again = gw.decide("car-0", 3.55, ahead_m=15.0)  # joins its overdue call: no wait
    assert again.timings_ms.mllm is None and again.fallback_reason == FallbackReason.MLLM_PENDING


def test_saturation_is_not_unavailability(gateways: list[Gateway]) -> None:
    """All allowed calls out: no call, no wait, mllm_saturated; the breaker stays closed."""
    gw = Gateway(FakeMllm("normal", delay_s=JETSON_TRT_S), mllm_max_inflight=2)
    gateways.append(gw)
    outs = [gw.decide(f"car-{i}", 0.0, ahead_m=15.0) for i in range(5)]
    assert [o.fallback_reason for o in outs] == [FallbackReason.MLLM_PENDING] * 2 + [
        FallbackReason.MLLM_SATURATED] * 3
    assert all(o.timings_ms.mllm is None for o in outs[2:])
    assert gw.sample("dual_aeb_gateway_mllm_calls_total", outcome="saturated") == 3
    assert gw.sample("dual_aeb_gateway_fallbacks_total", reason="mllm_saturated") == 3
    gw.decide("car-9", 2.0, ahead_m=15.0)  # the calls have answered: slots free again
    assert gw.service.replicas[0].breaker.state == 0
    assert gw.sample("dual_aeb_gateway_mllm_calls_total", outcome="ok") == 2


def test_a_busy_mllm_is_saturated_not_broken(gateways: list[Gateway]) -> None:
    """Its queue full (503 with Retry-After): mllm_saturated on every call, the breaker never
    opens, so the calls go on and the next free slot is used."""
    mllm = FakeMllm(fail="busy", delay_s=0.002)
    gw = Gateway(mllm, rule=FakeRule(rule_decision("early_warning", 2.5)), breaker_failures=3)
    gateways.append(gw)
    outs = [gw.decide("car", t) for t in ticks(1.0)]
    assert {o.fallback_reason for o in outs} == {FallbackReason.MLLM_SATURATED}
    assert len(mllm.requests) == len(outs) and gw.service.replicas[0].breaker.state == 0
    assert gw.sample("dual_aeb_gateway_mllm_calls_total", outcome="busy") == len(outs)
    mllm.fail = None
    assert gw.decide("car", 1.2).source == Source.MLLM


@pytest.mark.parametrize("fail, reason", [("error", FallbackReason.MLLM_ERROR),
                                          ("unavailable", FallbackReason.MLLM_UNAVAILABLE)])
def test_an_erroring_or_dead_mllm_opens_the_breaker(gateways: list[Gateway], fail: str,
                                                    reason: FallbackReason) -> None:
    mllm = FakeMllm(fail=fail, delay_s=0.002)
    gw = Gateway(mllm, rule=FakeRule(rule_decision("early_warning", 2.5)), breaker_failures=3)
    gateways.append(gw)
    outs = [gw.decide("car", t) for t in ticks(1.0)]
    assert [o.fallback_reason for o in outs[:3]] == [reason] * 3
    assert {o.fallback_reason for o in outs[3:]} == {FallbackReason.MLLM_UNAVAILABLE}
    assert len(mllm.requests) == 3 and gw.service.replicas[0].breaker.state == 2
    assert math.isnan(gw.sample("dual_aeb_gateway_mllm_latency_estimate_seconds",
                                upstream="mllm-0"))


class SpreadMllm(FakeMllm):
    """Answers its calls after the given delays, one per call in order."""

    def __init__(self, delays_s: list[float], **kw: Any) -> None:
        super().__init__(**kw)
        self._delays = list(delays_s)

    async def infer(self, request: Any, *, timeout_s: float) -> Any:
        self.delay_s = self._delays.pop(0)
        return await super().infer(request, timeout_s=timeout_s)


def _measured(delays_s: list[float], last_s: float) -> Gateway:
    """A gateway whose window holds one call of each of `delays_s` (one stream each, all
    sent at 0), and whose next call will take `last_s`."""
    gw = Gateway(SpreadMllm([*delays_s, last_s], action="emergency_braking", p=0.9),
                 mllm_max_inflight=len(delays_s) + 1)
    for i in range(len(delays_s)):
        gw.decide(f"warm-{i}", 0.0, ahead_m=15.0)
    return gw


def test_a_call_of_a_steady_mllm_is_joined_just_before_it_lands(
        gateways: list[Gateway]) -> None:
    """Every call 1.21-1.23 s: the stream's request 1.2 s into its call waits the last 10 ms
    and the verdict decides."""
    gw = _measured([JETSON_TRT_S + 0.002 * (k % 10) for k in range(16)], JETSON_TRT_S)
    gateways.append(gw)
    sent = gw.decide("car", 2.0, ahead_m=15.0)
    assert sent.timings_ms.mllm is None and sent.fallback_reason == FallbackReason.MLLM_PENDING
    joined = gw.decide("car", 3.2, ahead_m=15.0)
    assert joined.source == Source.MLLM and joined.fallback_reason is None
    assert joined.timings_ms.mllm == pytest.approx(10.0)


def test_a_call_near_the_typical_latency_of_a_batching_mllm_is_not_waited_for(
        gateways: list[Gateway]) -> None:
    """Answers spread over 1.0-1.75 s (each call landing when the batch it fell into ends):
    1.62 s into a call that will take 2 s, the typical latency (1.65 s) says 30 ms to go, but
    the spread (0.55 s) says that cannot be trusted within the request's 45 ms: it answers at
    once (mllm_pending) rather than waiting out its budget for nothing."""
    gw = _measured([1.0 + 0.05 * k for k in range(16)], 2.0)
    gateways.append(gw)
    gw.decide("car", 2.0, ahead_m=15.0)
    assert gw.sample("dual_aeb_gateway_mllm_latency_estimate_seconds",
                     upstream="mllm-0") == pytest.approx(1.65)
    assert gw.sample("dual_aeb_gateway_mllm_latency_spread_seconds",
                     upstream="mllm-0") == pytest.approx(0.55)
    late = gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="late")  # the first call's
    joined = gw.decide("car", 3.62, ahead_m=15.0)
    assert joined.timings_ms.mllm is None and joined.timings_ms.total == 0.0
    assert (joined.source, joined.fallback_reason) == (Source.RULE, FallbackReason.MLLM_PENDING)
    assert gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="late") == late == 1


@pytest.mark.parametrize(("now", "waits"), [("early_warning", True),
                                             ("emergency_braking", False)])
def test_a_call_whose_verdict_could_not_change_the_answer_is_not_waited_for(
        gateways: list[Gateway], now: str, waits: bool) -> None:
    """A call goes out with the rules warning (its request, with too little time to wait, answers
    at once); 10 ms later a request joins it with 45 ms to go, and the call is known to answer
    in 30 ms. If the rules still warn, it waits. If they now brake, no verdict on a warning
    prompt may lower that brake, and none can raise it: it answers at once (`unneeded`)."""
    rule = FakeRule(rule_decision("early_warning", 2.5))
    gw = Gateway(FakeMllm("normal", p=0.05, delay_s=0.03), rule=rule)
    gateways.append(gw)
    assert gw.decide("car", 0.0, ahead_m=15.0).timings_ms.mllm == 30.0  # measured: 30 ms
    sender = gw.decide("car", 4.0, ahead_m=15.0, budget_ms=15.0)  # its verdict stale by now
    assert sender.timings_ms.mllm is None and sender.fallback_reason is FallbackReason.MLLM_PENDING
    rule.decision = rule_decision(now, 2.5 if now == "early_warning" else 1.5)
    joined = gw.decide("car", 4.01, ahead_m=15.0)
    if waits:
        assert joined.timings_ms.mllm == pytest.approx(20.0)
        assert joined.source is Source.MLLM and joined.fallback_reason is None
        assert gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="unneeded") == 0
    else:
        assert joined.timings_ms.mllm is None and joined.timings_ms.total == 0.0
        assert joined.action == "emergency_braking" and joined.source is Source.RULE
        assert joined.fallback_reason is FallbackReason.MLLM_PENDING
        assert gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="unneeded") == 1


@pytest.mark.parametrize(("fresh_s", "pays"), [(3.0, False), (5.0, True)])
def test_a_call_whose_verdict_lands_stale_is_not_waited_for(
        gateways: list[Gateway], fresh_s: float, pays: bool) -> None:
    """The paper's untuned Orin (3.87 s) against the default 3 s freshness: a request that
    joins a call about to land does not wait for it, since its verdict would be stale for
    that request (`unneeded`); with a 5 s freshness the same requests wait, and are paid."""
    gw = Gateway(FakeMllm("emergency_braking", p=0.9, delay_s=3.87),
                 arbitration={"mllm_fresh_s": fresh_s})
    gateways.append(gw)
    outs = [gw.decide("car", t, ahead_m=15.0) for t in ticks(12.0)]
    answered = gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="answered")
    unneeded = gw.sample("dual_aeb_gateway_mllm_waits_total", outcome="unneeded")
    assert outs[0].timings_ms.mllm == 45.0  # the first call, nothing known yet: to the deadline
    if pays:
        assert answered >= 1 and unneeded == 0
        assert any(o.source is Source.MLLM for o in outs)
    else:
        assert answered == 0 and unneeded >= 1
        assert all(o.timings_ms.mllm is None for o in outs[1:])
        assert all(o.source is Source.RULE for o in outs)  # every verdict stale on arrival
