"""The decide core in-process, with fake clients: policy, budget, cache, breaker, bounds."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from gw_helpers import FRAME, FakeMllm, FakeRule, png_frame, rule_decision, scene

from gateway.clients import LocalRuleClient
from gateway.config import GatewaySettings
from gateway.decision_log import DecisionLog, read_log
from gateway.service import DecideService, input_digest
from proto import DecideRequest, FallbackReason, Source


def service(*, rule: Any = None, mllm: Any = None, log: DecisionLog | None = None,
            **settings: Any) -> DecideService:
    return DecideService(GatewaySettings(log_path=None, **settings), rule=rule or FakeRule(),
                         local_rule=LocalRuleClient(), mllm=mllm, log=log)


def request(stream: str, t: float, *, frame: str | None = FRAME,
            budget_ms: float | None = 50.0, ahead_m: float | None = None) -> DecideRequest:
    return DecideRequest(stream_id=stream, timestamp=t, scene=scene(ahead_m), frame=frame,
                         budget_ms=budget_ms)


def run(body: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(body())


def test_interval_respected_over_a_simulated_stream() -> None:
    async def body() -> None:
        mllm = FakeMllm("normal")
        svc = service(mllm=mllm)
        sources = []
        for i in range(201):  # 20 s at 10 Hz, the rules say normal throughout
            out = await svc.decide(request("car", i * 0.1))
            sources.append(out.source)
        await svc.aclose()
        # calls at t = 0, 2.5, 5.0, ..., 20.0: one every mllm_interval_s
        assert len(mllm.requests) == 9
        assert sources.count(Source.MLLM) == 9
        # in between, the verdict applies while fresh (3 s > 2.5 s): cached, never stale
        assert sources.count(Source.MLLM_CACHED) == 192
    run(body)


def test_non_normal_rule_asks_every_time_but_one_call_in_flight() -> None:
    async def body() -> None:
        mllm = FakeMllm("emergency_braking", p=0.9, delay_s=0.2)
        svc = service(rule=FakeRule(rule_decision("emergency_braking", 1.5)), mllm=mllm)
        outs = [await svc.decide(request("car", i * 0.05, budget_ms=20)) for i in range(6)]
        assert len(mllm.requests) == 1 and mllm.max_concurrent == 1
        assert {o.fallback_reason for o in outs} == {FallbackReason.MLLM_PENDING}
        assert all(o.action == "emergency_braking" and o.source == "rule" for o in outs)
        await asyncio.sleep(0.25)  # the call ends in the background
        out = await svc.decide(request("car", 0.4, budget_ms=20))  # sends the next call
        assert (out.source, out.fallback_reason) == (Source.MLLM_CACHED,
                                                     FallbackReason.MLLM_PENDING)
        # while that call runs, the fresh verdict applies at once: no waiting on the call
        t = time.perf_counter()
        out = await svc.decide(request("car", 0.45, budget_ms=20))
        assert (time.perf_counter() - t) * 1e3 < 10
        assert (out.source, out.fallback_reason, out.mllm_age_s) == (Source.MLLM_CACHED, None,
                                                                     0.45)
        await asyncio.sleep(0)  # (a call not waited for starts once the request is answered)
        assert len(mllm.requests) == 2
        await svc.aclose()
    run(body)


def test_slow_mllm_answer_in_budget_then_cached_verdict() -> None:
    async def body() -> None:
        mllm = FakeMllm("early_warning", p=0.35, delay_s=0.15)
        svc = service(mllm=mllm)
        t = time.perf_counter()
        first = await svc.decide(request("car", 0.0, budget_ms=30))
        elapsed_ms = (time.perf_counter() - t) * 1e3
        assert elapsed_ms < 30 + 50  # the budget, plus what a loaded CI machine may stall
        assert (first.source, first.fallback_reason) == (Source.RULE, FallbackReason.MLLM_PENDING)
        await asyncio.sleep(0.6)  # the 0.15 s call ends in the background, with room to spare
        later = await svc.decide(request("car", 0.5, budget_ms=30))
        assert (later.source, later.action, later.brake_signal) == (Source.MLLM_CACHED,
                                                                    "early_warning", 0.35)
        assert later.mllm_age_s == 0.5 and later.fallback_reason is None
        stale = await svc.decide(request("car", 3.01, frame=None, budget_ms=30))
        assert stale.source == Source.RULE and stale.mllm is None  # 3.01 s > mllm_fresh_s
        await svc.aclose()
    run(body)


def test_fast_mllm_decides_fresh() -> None:
    async def body() -> None:
        svc = service(rule=FakeRule(rule_decision("emergency_braking", 1.5)),
                      mllm=FakeMllm("normal", p=0.05, delay_s=0.005))
        out = await svc.decide(request("car", 0.0))
        assert (out.action, out.brake, out.source, out.brake_signal) == ("normal", False,
                                                                         Source.MLLM, 0.05)
        assert out.mllm is not None and out.mllm_age_s == 0.0 and out.timings_ms.mllm
        await svc.aclose()
    run(body)


def test_no_frame_no_mllm_call() -> None:
    async def body() -> None:
        mllm = FakeMllm("emergency_braking")
        svc = service(rule=FakeRule(rule_decision("emergency_braking", 1.5)), mllm=mllm)
        out = await svc.decide(request("car", 0.0, frame=None))
        assert not mllm.requests and out.source == Source.RULE and out.fallback_reason is None
        await svc.aclose()
    run(body)


def test_dead_mllm_opens_the_breaker_and_costs_nothing() -> None:
    async def body() -> None:
        mllm = FakeMllm(fail="unavailable")
        svc = service(rule=FakeRule(rule_decision("early_warning", 2.5)), mllm=mllm,
                      breaker_failures=3)
        outs = [await svc.decide(request("car", i * 0.1)) for i in range(10)]
        assert len(mllm.requests) == 3  # then the breaker is open: no more calls
        assert {o.fallback_reason for o in outs} == {FallbackReason.MLLM_UNAVAILABLE}
        # no wait for the dead MLLM: well inside the 50 ms budget (the rule's 1 ms and the
        # loop's turns, however loaded the machine)
        assert all(o.timings_ms.total < 25 for o in outs[3:])
        assert all(o.timings_ms.mllm is None for o in outs[3:])
        await svc.aclose()
    run(body)


def sample(svc: DecideService, name: str, **labels: str) -> float | None:
    return svc.metrics.registry.get_sample_value(name, labels)


def test_metrics_count_and_gauges_read_the_live_state() -> None:
    """Counters by label, and gauges (breakers, streams, calls in flight) read when scraped."""
    async def body() -> None:
        mllm = FakeMllm("normal", delay_s=0.2)
        svc = service(rule=FakeRule(rule_decision("early_warning", 2.5)), mllm=mllm,
                      budget_ms=10, breaker_failures=1)
        for i in range(3):
            await svc.decide(request(f"car-{i}", 0.0))
        assert sample(svc, "dual_aeb_gateway_streams") == 3
        assert sample(svc, "dual_aeb_gateway_mllm_inflight") == 3
        assert sample(svc, "dual_aeb_gateway_decisions_total", action="early_warning",
                      source="rule") == 3
        assert sample(svc, "dual_aeb_gateway_fallbacks_total", reason="mllm_pending") == 3
        assert sample(svc, "dual_aeb_gateway_rule_calls_total", outcome="ok") == 3
        await asyncio.sleep(0.3)
        assert sample(svc, "dual_aeb_gateway_mllm_inflight") == 0
        assert sample(svc, "dual_aeb_gateway_mllm_calls_total", outcome="ok") == 3
        assert sample(svc, "dual_aeb_gateway_breaker_state", upstream="mllm-0") == 0
        svc.replicas[0].breaker.record_failure()  # no request since: the gauge still reads it
        assert sample(svc, "dual_aeb_gateway_breaker_state", upstream="mllm-0") == 2
        assert sample(svc, "dual_aeb_gateway_breaker_state", upstream="rule") == 0
        await svc.aclose()
    run(body)


def test_an_mllm_refusing_one_input_keeps_the_breaker_closed() -> None:
    """A 4xx is about the request, not the MLLM's health: other streams keep their MLLM."""
    async def body() -> None:
        mllm = FakeMllm(fail="rejected")
        svc = service(rule=FakeRule(rule_decision("early_warning", 2.5)), mllm=mllm,
                      breaker_failures=3)
        outs = [await svc.decide(request(f"car-{i}", 0.0)) for i in range(6)]
        assert len(mllm.requests) == 6  # every stream still gets its call
        assert {o.fallback_reason for o in outs} == {FallbackReason.MLLM_ERROR}
        await svc.aclose()
    run(body)


def test_mllm_error_is_reported() -> None:
    async def body() -> None:
        svc = service(rule=FakeRule(rule_decision("early_warning", 2.5)),
                      mllm=FakeMllm(fail="timeout"))
        out = await svc.decide(request("car", 0.0))
        assert out.fallback_reason == FallbackReason.MLLM_TIMEOUT and out.source == "rule"
        await svc.aclose()
    run(body)


def test_bounded_concurrency_towards_the_mllm() -> None:
    async def body() -> None:
        mllm = FakeMllm("normal", delay_s=0.3)
        svc = service(rule=FakeRule(rule_decision("early_warning", 2.5)), mllm=mllm,
                      mllm_max_inflight=2, budget_ms=10)
        outs = [await svc.decide(request(f"car-{i}", 0.0)) for i in range(5)]
        await asyncio.sleep(0)
        assert len(mllm.requests) == 2
        assert [o.fallback_reason for o in outs] == [FallbackReason.MLLM_PENDING] * 2 + \
            [FallbackReason.MLLM_SATURATED] * 3
        assert sample(svc, "dual_aeb_gateway_fallbacks_total", reason="mllm_saturated") == 3
        assert sample(svc, "dual_aeb_gateway_mllm_calls_total", outcome="saturated") == 3
        assert svc.replicas[0].breaker.state == 0  # busy is not broken
        await svc.aclose()
    run(body)


def test_rule_service_down_or_late_gives_the_in_process_decision() -> None:
    async def body() -> None:
        for rule in (FakeRule(fail=True), FakeRule(rule_decision("normal"), delay_s=1.0)):
            svc = service(rule=rule, mllm=None)
            t = time.perf_counter()
            out = await svc.decide(request("car", 0.0, ahead_m=15.0, budget_ms=50))
            assert (time.perf_counter() - t) * 1e3 < 50
            assert out.fallback_reason == FallbackReason.RULE_SERVICE_UNAVAILABLE
            assert out.action == "emergency_braking" and out.rule.critical_agent_id == "veh-7"
            await svc.aclose()
    run(body)


def test_tiny_budget_skips_the_rule_service() -> None:
    async def body() -> None:
        rule = FakeRule()
        svc = service(rule=rule, mllm=None, margin_ms=1.0)
        out = await svc.decide(request("car", 0.0, budget_ms=4))
        assert rule.calls == 0 and out.fallback_reason == "rule_service_unavailable"
        await svc.aclose()
    run(body)


def test_every_decision_is_logged(tmp_path: Path) -> None:
    async def body() -> None:
        log = DecisionLog(tmp_path / "d.jsonl")
        svc = service(mllm=FakeMllm("normal"), log=log)
        answers = [await svc.decide(request("car", i * 0.1), client_request_id=f"r{i}")
                   for i in range(5)]
        await svc.aclose()
        records = read_log(tmp_path / "d.jsonl")
        # each with the answer's timings: the rule, the MLLM wait (none: not waited), total
        assert [(r["rule_ms"], r["mllm_ms"], r["total_ms"]) for r in records] == [
            (a.timings_ms.rule, a.timings_ms.mllm, a.timings_ms.total) for a in answers]
        assert all(r["rule_ms"] > 0 and r["total_ms"] >= r["rule_ms"] for r in records)
        assert [r["client_request_id"] for r in records] == [f"r{i}" for i in range(5)]
        assert len({r["request_id"] for r in records}) == 5  # the gateway's own ids
        first = records[0]
        assert {"stream_id", "timestamp", "input_sha256", "rule", "mllm", "action", "source",
                "fallback_reason", "reason"} <= set(first)
        assert first["mllm"]["action"] == "normal" and first["rule"]["action"] == "normal"
        assert len({r["input_sha256"] for r in records}) == 1  # same scene and frame
    run(body)


def test_in_process_rule_reads_the_rule_services_environment(monkeypatch) -> None:
    monkeypatch.setenv("DUAL_AEB_RULE_CORE__POLICY", "paper")
    decision = LocalRuleClient.from_environment().assess_now(scene(15.0))
    assert decision.policy == "paper"
    assert LocalRuleClient().assess_now(scene(15.0)).policy == "graded"


def test_a_failing_log_does_not_withhold_the_answer(tmp_path: Path) -> None:
    class BrokenLog(DecisionLog):
        def append(self, record: dict) -> None:
            raise OSError(28, "No space left on device")

    async def body() -> None:
        svc = service(mllm=None, log=BrokenLog(tmp_path / "d.jsonl"))
        out = await svc.decide(request("car", 0.0))
        assert out.action == "normal"
        assert svc.metrics.log_errors._value.get() == 1
        await svc.aclose()
    run(body)


def test_an_infer_request_the_mllm_would_refuse_is_not_sent() -> None:
    async def body() -> None:
        mllm = FakeMllm("normal")
        long_prompt = rule_decision("early_warning", 2.5).model_copy(
            update={"aeb_prompt": "x" * 5000})  # over the contract's 4000 characters
        svc = service(rule=FakeRule(long_prompt), mllm=mllm)
        out = await svc.decide(request("car", 0.0))
        assert not mllm.requests and out.fallback_reason == FallbackReason.MLLM_ERROR
        assert out.action == "early_warning" and out.source == "rule"
        await svc.aclose()
    run(body)


class OverlappingRule(FakeRule):
    """A RuleClient that calls on_sent, as HttpRuleClient does."""

    def __init__(self) -> None:
        super().__init__()
        self.sent = 0

    async def assess(self, scene: Any, *, scene_json: bytes | None = None, timeout_s: float,
                     on_sent: Callable[[], object] | None = None) -> Any:
        assert on_sent is not None
        on_sent()
        self.sent += 1
        return await super().assess(scene, scene_json=scene_json, timeout_s=timeout_s)


@pytest.mark.parametrize("overlapping", [False, True])
def test_input_digest_in_the_log_for_small_and_large_frames(tmp_path: Path,
                                                            overlapping: bool) -> None:
    """The same digest whether it is taken inline, on the thread, or while the rule service
    computes (a client that overlaps)."""
    async def body() -> None:
        log = DecisionLog(tmp_path / "d.jsonl")
        rule = OverlappingRule() if overlapping else FakeRule()
        svc = service(rule=rule, mllm=None, log=log)
        large = png_frame(200)  # about 120 kB
        frames = [FRAME, large]  # inline, and hashed on the thread
        for i, frame in enumerate(frames):
            await svc.decide(request("car", float(i), frame=frame))
        await svc.decide(request("car", 2.0, frame=None))
        await svc.aclose()
        records = read_log(tmp_path / "d.jsonl")
        scene_json = scene().model_dump_json().encode()
        assert [r["input_sha256"] for r in records] == [
            input_digest(scene_json, f) for f in (*frames, None)]
        assert len({r["input_sha256"] for r in records}) == 3
        assert getattr(rule, "sent", 3) == 3
    run(body)


def test_tight_budgets_do_not_open_the_rule_breaker() -> None:
    async def body() -> None:
        slow = FakeRule(rule_decision("normal"), delay_s=0.05)
        svc = service(rule=slow, mllm=None)
        for i in range(5):  # 12 ms budgets leave the rule service 2 ms: too little, not sick
            out = await svc.decide(request("car", i * 0.1, budget_ms=12))
            assert out.fallback_reason == FallbackReason.RULE_SERVICE_UNAVAILABLE
        assert slow.calls == 5 and svc.rule_breaker.state == 0  # still closed
        for i in range(3):  # given its full 20 ms and still late: that opens it
            await svc.decide(request("car", 1 + i * 0.1, budget_ms=50))
        assert svc.rule_breaker.state == 2
        await svc.aclose()
    run(body)


def test_wants_frame_names_the_frames_a_stream_would_use() -> None:
    """Kept for the window (every window_span_s / (window_frames - 1) = 0.4 s) or the newest
    of a call the request may send; nothing without an MLLM."""
    async def body() -> None:
        calm, hazard = rule_decision("normal"), rule_decision("early_warning", 2.5)
        assert not service(mllm=None).wants_frame(request("car", 0.0, frame=None), hazard)
        svc = service(mllm=FakeMllm("normal"))
        assert svc.wants_frame(request("car", 0.0, frame=None), calm)  # a new stream
        assert "car" not in svc.streams  # asking changes nothing
        wanted = []
        for i in range(10):  # the rules calm: frames on the window's grid only
            t = round(0.1 * i, 1)
            if svc.wants_frame(request("car", t, frame=None), calm):
                wanted.append(t)
                await svc.decide(request("car", t))
            else:
                await svc.decide(request("car", t, frame=None))
        assert wanted == [0.0, 0.4, 0.8]
        assert len(svc.streams.peek("car").kept) == 3
        assert svc.wants_frame(request("car", 1.0, frame=None), hazard)  # the MLLM is due
        assert not svc.wants_frame(request("car", 0.1, frame=None), hazard)  # out of order
        assert svc.wants_frame(request("car", 2.5, frame=None), calm)  # the interval is due
        await svc.aclose()
    run(body)


def test_a_request_out_of_order_is_decided_without_a_call_and_changes_no_state(
        tmp_path: Path) -> None:
    """A stream's older request decided after a newer one (two in flight, the older one
    slower): the rules decide it, with a verdict only from a window no newer than it; the
    stream keeps its clock, window, latest action and calls."""
    async def body() -> None:
        mllm, rule = FakeMllm("early_warning", p=0.35), FakeRule()
        log = DecisionLog(tmp_path / "d.jsonl")
        svc = service(rule=rule, mllm=mllm, log=log)
        for i in range(28):  # 0.0 .. 2.7 at 10 Hz: calls at 0.0 and 2.5
            await svc.decide(request("car", i * 0.1))
        state = svc.streams.peek("car")
        assert state is not None and len(mllm.requests) == 2
        before = (state.episode, state.last_timestamp, state.window(), state.last_call,
                  state.last_action, state.verdict)
        late = await svc.decide(request("car", 2.65))  # after the 2.5 window: fresh for it
        assert (late.source, late.mllm_age_s) == (Source.MLLM_CACHED, 0.15)
        older = await svc.decide(request("car", 2.3))  # before it: only the rules
        assert (older.source, older.action, older.mllm) == (Source.RULE, "normal", None)
        assert late.fallback_reason is older.fallback_reason is None  # no call was due
        rule.decision = rule_decision("emergency_braking", 1.5)  # a call would be wanted
        braking = await svc.decide(request("car", 2.4))
        assert (braking.source, braking.action, braking.fallback_reason) == (
            Source.RULE, "emergency_braking", FallbackReason.OUT_OF_ORDER)
        assert len(mllm.requests) == 2
        assert (state.episode, state.last_timestamp, state.window(), state.last_call,
                state.last_action, state.verdict) == before
        rule.decision = rule_decision("normal")
        await svc.decide(request("car", 1.6))  # 1.1 s behind: a new episode
        assert state.episode == before[0] + 1
        await svc.aclose()
        log.close()
        calls = [(r["timestamp"], r["mllm_call"]) for r in read_log(tmp_path / "d.jsonl")]
        assert calls[-4:] == [(2.65, "out_of_order"), (2.3, "out_of_order"),
                              (2.4, "out_of_order"), (1.6, "sent")]
    run(body)


def test_a_late_request_that_began_an_episode_does_not_lock_the_stream_out() -> None:
    """A request decided seconds after its stream's newer ones starts a new episode; the
    stream's next request steps forward from the furthest its clock went, not 422."""
    from pydantic import ValidationError

    async def body() -> None:
        svc = service(max_timestamp_step_s=10.0)
        for i in range(5):
            await svc.decide(request("car", 20.0 + i * 0.1))
        await svc.decide(request("car", 5.0))  # 15.4 s late: a new episode
        state = svc.streams.peek("car")
        assert state is not None and state.episode == 1
        out = await svc.decide(request("car", 20.5))
        assert out.action == "normal" and state.last_timestamp == 20.5
        with pytest.raises(ValidationError):  # the step is still bounded
            await svc.decide(request("car", 20.5 + 10.001))
        await svc.aclose()
    run(body)


def test_a_timestamp_far_ahead_is_refused_and_leaves_the_stream_as_it_was() -> None:
    """One request with a huge timestamp would otherwise make every later request of the
    stream a 'backward' step, a new episode each time (its verdict and window dropped)."""
    from pydantic import ValidationError

    async def body() -> None:
        svc = service(mllm=FakeMllm("early_warning"), max_timestamp_step_s=10.0)
        for i in range(5):
            await svc.decide(request("victim", i * 0.1))
        state = svc.streams.peek("victim")
        before = (state.episode, state.last_timestamp, state.verdict is not None)
        for t in (1e308, 0.4 + 10.001):
            with pytest.raises(ValidationError) as info:
                await svc.decide(request("victim", t))
            assert info.value.errors()[0]["loc"] == ("timestamp",)
        assert (state.episode, state.last_timestamp, state.verdict is not None) == before
        await svc.decide(request("victim", 0.4 + 9.9))  # within the step: accepted
        assert state.episode == before[0]
        await svc.decide(request("victim", 0.0))  # backward: a new episode, allowed
        assert state.episode == before[0] + 1
        await svc.decide(request("fresh", 1e9))  # a stream's first request: any clock
        await svc.aclose()
    run(body)


def test_a_stream_forgotten_for_idleness_starts_afresh_whatever_its_clock() -> None:
    """The checks judge the stream the table holds: one idle past stream_idle_s is gone, so
    its id starts a new stream (any timestamp, any owner), as the table itself would."""
    now = [0.0]

    async def body() -> None:
        svc = DecideService(GatewaySettings(log_path=None, stream_idle_s=60.0,
                                            max_timestamp_step_s=10.0),
                            rule=FakeRule(), local_rule=LocalRuleClient(), mllm=None,
                            log=None, clock=lambda: now[0])
        await svc.decide(request("car", 5.0), client="car-a")
        now[0] += 61.0  # silent past stream_idle_s
        await svc.decide(request("car", 500.0), client="car-b")  # no 422, no 403
        assert svc.streams.peek("car").owner == "car-b"
        await svc.aclose()
    run(body)


def test_a_brake_the_mllm_raised_is_asked_about_again_at_once() -> None:
    """The rules see nothing; the MLLM's escalation holds only while the MLLM, asked again
    on the next request (not after the 2.5 s interval), still sees its cause."""
    async def body() -> None:
        mllm = FakeMllm("emergency_braking", p=0.9)
        svc = service(mllm=mllm)  # FakeRule: normal throughout
        out = await svc.decide(request("car", 0.0))
        assert (out.action, out.source) == ("emergency_braking", Source.MLLM)
        mllm.action, mllm.p = "normal", 0.1
        out = await svc.decide(request("car", 0.1))
        assert len(mllm.requests) == 2  # asked again, 0.1 s after the last call
        assert (out.action, out.source) == ("normal", Source.MLLM)
        await svc.decide(request("car", 0.2))
        assert len(mllm.requests) == 2  # back to the interval
        await svc.aclose()
    run(body)


def test_a_phantom_flickering_between_warning_and_brake_is_lowered_by_the_verdict_on_the_brake(
        ) -> None:
    """The newest verdict answered the rule's warning; the rule brakes again while the next
    call runs: the older fresh verdict that answered its brake (for the same agent) decides."""
    async def body() -> None:
        rule = FakeRule(rule_decision("emergency_braking", 1.5))
        mllm = FakeMllm("normal", p=0.05)
        svc = service(rule=rule, mllm=mllm)
        out = await svc.decide(request("car", 0.0))  # judged emergency_braking: lowered
        assert (out.action, out.source) == ("normal", Source.MLLM)
        rule.decision = rule_decision("early_warning", 2.5)
        out = await svc.decide(request("car", 0.1))  # judged early_warning
        assert (out.action, out.source) == ("normal", Source.MLLM)
        rule.decision = rule_decision("emergency_braking", 1.6)
        mllm.delay_s = 0.3  # this request's own call cannot answer within its budget
        out = await svc.decide(request("car", 0.2, budget_ms=20))
        assert len(mllm.requests) == 3
        assert (out.action, out.source, out.mllm_age_s) == ("normal", Source.MLLM_CACHED, 0.2)
        assert "the newest verdict that judged emergency_braking" in out.reason
        await svc.aclose()
    run(body)


def test_a_brake_raised_during_a_call_is_the_next_calls_prompt() -> None:
    async def body() -> None:
        rule = FakeRule(rule_decision("early_warning", 2.4))
        mllm = FakeMllm("normal", p=0.05, delay_s=0.2)
        svc = service(rule=rule, mllm=mllm)
        await svc.decide(request("car", 0.0, budget_ms=20))  # call 1: the warning
        rule.decision = rule_decision("emergency_braking", 1.9)
        out = await svc.decide(request("car", 0.1, budget_ms=20))  # joins call 1
        assert out.action == "emergency_braking" and len(mllm.requests) == 1
        await asyncio.sleep(0.25)
        rule.decision = rule_decision("early_warning", 2.1)
        await svc.decide(request("car", 0.2, budget_ms=20))  # call 2
        await asyncio.sleep(0)  # (a call not waited for starts once the request is answered)
        assert [r.aeb_prompt for r in mllm.requests] == [
            "Initial decision: early_warning.", "Initial decision: emergency_braking."]
        await asyncio.sleep(0.25)
        await svc.decide(request("car", 0.3, budget_ms=20))  # call 3: the present again
        await asyncio.sleep(0)
        assert mllm.requests[-1].aeb_prompt == "Initial decision: early_warning."
        await svc.aclose()
    run(body)


class StarvedRule(FakeRule):
    """A rule client on a starved CPU: this process is off the CPU past its call's timeout
    (a blocking sleep holds the event loop), then the timer fires, late."""

    async def assess(self, scene: Any, *, scene_json: bytes | None = None, timeout_s: float,
                     on_sent: Callable[[], object] | None = None) -> Any:
        self.calls += 1
        async with asyncio.timeout(timeout_s):
            time.sleep(2 * timeout_s)  # the loop is held: no timer can fire meanwhile
            await asyncio.sleep(1.0)
        raise AssertionError("unreachable: the timeout fires at the await")


def test_a_starved_cpu_does_not_open_the_rule_breaker() -> None:
    """Timeouts the gateway read late (its own timer fired long after it was due) say the
    CPU was starved, not that the rule service is sick; timeouts read on time open it."""
    async def body() -> None:
        starved = StarvedRule(rule_decision("normal"))
        svc = service(rule=starved, mllm=None)
        for i in range(5):
            out = await svc.decide(request("car", i * 0.1, ahead_m=15.0, budget_ms=200))
            assert out.fallback_reason == FallbackReason.RULE_SERVICE_UNAVAILABLE
            assert out.action == "emergency_braking"  # the in-process decision
        assert starved.calls == 5 and svc.rule_breaker.state == 0  # still closed
        await svc.aclose()
        slow = FakeRule(rule_decision("normal"), delay_s=1.0)  # late, on time
        svc = service(rule=slow, mllm=None)
        for i in range(3):
            await svc.decide(request("car", i * 0.1, budget_ms=200))
        assert svc.rule_breaker.state == 2  # open
        await svc.aclose()
    run(body)
