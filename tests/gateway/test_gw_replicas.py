"""Several MLLM replicas: the chooser (pure), and the decide core with two fake replicas."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from gw_helpers import FRAME, FakeMllm, FakeRule, rule_decision, scene

from gateway.breaker import BreakerState, CircuitBreaker
from gateway.clients import LocalRuleClient
from gateway.config import GatewaySettings
from gateway.decision_log import DecisionLog, read_log
from gateway.latency import LatencyEstimate
from gateway.replicas import Replica, ReplicaSet, replica_name
from gateway.service import DecideService
from proto import DecideRequest, FallbackReason, Source

# -- the chooser ---------------------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def replica_set(n: int, *, max_inflight: int = 8, clock: Clock | None = None,
                failures: int = 1) -> ReplicaSet:
    clock = clock or Clock()
    return ReplicaSet([Replica(replica_name(i), FakeMllm(),
                               CircuitBreaker(failures=failures, reset_s=5.0, clock=clock),
                               LatencyEstimate()) for i in range(n)],
                      max_inflight=max_inflight)


def pick(replicas: ReplicaSet) -> str | None:
    replica, _ = replicas.choose()
    return None if replica is None else replica.name


def test_ties_go_round_robin_and_the_sequence_is_deterministic() -> None:
    first = [pick(replica_set(3)) for _ in range(2)]
    assert first == ["mllm-0", "mllm-0"]  # a fresh set starts at the first replica
    replicas = replica_set(3)
    assert [pick(replicas) for _ in range(7)] == ["mllm-0", "mllm-1", "mllm-2", "mllm-0",
                                                 "mllm-1", "mllm-2", "mllm-0"]


def test_the_least_loaded_replica_takes_the_call() -> None:
    replicas = replica_set(3)
    replicas[0].sent("a", at=0.0)
    replicas[0].sent("b", at=0.0)
    replicas[1].sent("c", at=0.0)
    assert pick(replicas) == "mllm-2"
    replicas[2].sent("d", at=0.0)
    replicas[2].sent("e", at=0.0)
    assert pick(replicas) == "mllm-1"  # 2, 1, 2 in flight
    replicas[0].ended("a")
    replicas[0].ended("b")
    assert pick(replicas) == "mllm-0"
    assert replicas.inflight == 3


def test_open_breakers_are_skipped_and_a_half_open_one_gets_its_one_probe() -> None:
    clock = Clock()
    replicas = replica_set(2, clock=clock)
    replicas[0].breaker.record_failure()  # one failure opens (failures=1)
    assert [pick(replicas) for _ in range(3)] == ["mllm-1"] * 3
    replicas[1].sent("x", at=0.0)  # busy, yet the open one is not taken
    assert pick(replicas) == "mllm-1"
    clock.t = 5.0  # mllm-0 half-open, holding no call: the next call is its probe
    assert replicas[0].breaker.state is BreakerState.HALF_OPEN
    assert pick(replicas) == "mllm-0"
    assert [pick(replicas) for _ in range(2)] == ["mllm-1"] * 2  # the probe is out
    replicas[0].breaker.record_success()
    assert pick(replicas) == "mllm-0"


def test_why_no_replica_is_chosen() -> None:
    replicas = replica_set(2, max_inflight=1)
    for replica in replicas:
        replica.sent(replica.name, at=0.0)
    assert replicas.choose() == (None, "saturated")  # healthy, all full
    replicas[0].breaker.record_failure()
    assert replicas.choose() == (None, "saturated")  # one healthy one, full
    replicas[1].breaker.record_failure()
    assert replicas.choose() == (None, "unavailable")  # every breaker open
    assert ReplicaSet([], max_inflight=1).choose() == (None, "unavailable")


def test_a_full_replica_is_passed_over_for_one_with_room() -> None:
    replicas = replica_set(2, max_inflight=2)
    replicas[0].sent("a", at=0.0)
    replicas[0].sent("b", at=0.0)
    replicas[1].breaker.record_failure()
    assert replicas.choose() == (None, "saturated")
    with pytest.raises(ValueError):
        ReplicaSet([replicas[0], replicas[0]], max_inflight=1)


# -- the decide core with two replicas -----------------------------------------------------


def service(mllm: Any, *, log: DecisionLog | None = None, rule: str = "early_warning",
            **settings: Any) -> DecideService:
    """The rules warn by default: every request wants the MLLM."""
    decision = rule_decision(rule, None if rule == "normal" else 2.5)
    return DecideService(GatewaySettings(log_path=None, **settings), rule=FakeRule(decision),
                         local_rule=LocalRuleClient(), mllm=mllm, log=log)


def request(stream: str, t: float = 0.0, budget_ms: float = 50.0) -> DecideRequest:
    return DecideRequest(stream_id=stream, timestamp=t, scene=scene(), frame=FRAME,
                         budget_ms=budget_ms)


def run(body: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(body())


def sample(svc: DecideService, name: str, **labels: str) -> float | None:
    return svc.metrics.registry.get_sample_value(name, labels)


def test_calls_spread_over_both_replicas_and_the_log_names_each(tmp_path: Path) -> None:
    async def body() -> None:
        a, b = FakeMllm("early_warning", p=0.3), FakeMllm("early_warning", p=0.3)
        svc = service([a, b], log=DecisionLog(tmp_path / "d.jsonl"), rule="normal")
        outs = [await svc.decide(request(f"car-{i}")) for i in range(6)]
        assert {o.source for o in outs} == {Source.MLLM}  # each answered in its budget
        assert (len(a.requests), len(b.requests)) == (3, 3)
        assert sample(svc, "dual_aeb_gateway_mllm_replica_calls_total", upstream="mllm-0",
                      outcome="ok") == 3
        assert sample(svc, "dual_aeb_gateway_mllm_replica_calls_total", upstream="mllm-1",
                      outcome="ok") == 3
        assert sample(svc, "dual_aeb_gateway_mllm_calls_total", outcome="ok") == 6
        assert sample(svc, "dual_aeb_gateway_mllm_call_seconds_count", upstream="mllm-1") == 3
        for name in ("mllm-0", "mllm-1"):
            assert sample(svc, "dual_aeb_gateway_breaker_state", upstream=name) == 0
            assert sample(svc, "dual_aeb_gateway_mllm_replica_inflight", upstream=name) == 0
            assert sample(svc, "dual_aeb_gateway_mllm_latency_estimate_seconds",
                          upstream=name) >= 0
        # the MLLM not due (rules normal, within the interval): the cached verdict, the
        # replica's that answered it
        cached = await svc.decide(request("car-1", 0.5))
        assert cached.source == Source.MLLM_CACHED
        await svc.aclose()
        records = read_log(tmp_path / "d.jsonl")
        assert [r["mllm_replica"] for r in records[:6]] == ["mllm-0", "mllm-1"] * 3
        assert [r["mllm"]["replica"] for r in records[:6]] == ["mllm-0", "mllm-1"] * 3
        assert records[6]["mllm_call"] == "not_due" and records[6]["mllm_replica"] is None
        assert records[6]["mllm"]["replica"] == "mllm-1" and records[6]["mllm"]["cached"]
    run(body)


def test_slower_replica_gets_fewer_calls_while_busy() -> None:
    """Least loaded, not round robin: a replica still holding its calls is passed over."""
    async def body() -> None:
        slow, fast = FakeMllm(delay_s=0.3), FakeMllm()
        svc = service([slow, fast], budget_ms=10)
        for i in range(6):
            await svc.decide(request(f"car-{i}"))
            await asyncio.sleep(0.01)  # the fast replica's calls end in between
        assert (len(slow.requests), len(fast.requests)) == (1, 5)
        await svc.aclose()
    run(body)


def test_an_erroring_replica_opens_its_breaker_and_the_other_takes_the_calls() -> None:
    async def body() -> None:
        bad, good = FakeMllm(fail="error"), FakeMllm("early_warning", p=0.3)
        svc = service([bad, good], breaker_failures=2)
        outs = [await svc.decide(request(f"car-{i}")) for i in range(10)]
        assert len(bad.requests) == 2  # two failures open its breaker; none since
        assert len(good.requests) == 8
        reasons = [o.fallback_reason for o in outs]
        assert reasons.count(FallbackReason.MLLM_ERROR) == 2  # the calls that went to it
        assert FallbackReason.MLLM_UNAVAILABLE not in reasons
        assert sample(svc, "dual_aeb_gateway_breaker_state", upstream="mllm-0") == 2
        assert sample(svc, "dual_aeb_gateway_breaker_state", upstream="mllm-1") == 0
        assert sample(svc, "dual_aeb_gateway_mllm_replica_calls_total", upstream="mllm-0",
                      outcome="error") == 2
        assert sample(svc, "dual_aeb_gateway_mllm_calls_total", outcome="breaker_open") == 0
        await svc.aclose()
    run(body)


def test_both_replicas_dead_is_mllm_unavailable() -> None:
    async def body() -> None:
        dead = [FakeMllm(fail="unavailable"), FakeMllm(fail="unavailable")]
        svc = service(dead, breaker_failures=1)
        outs = [await svc.decide(request(f"car-{i}")) for i in range(5)]
        assert [len(d.requests) for d in dead] == [1, 1]
        assert {o.fallback_reason for o in outs} == {FallbackReason.MLLM_UNAVAILABLE}
        assert {o.source for o in outs} == {Source.RULE}
        assert sample(svc, "dual_aeb_gateway_mllm_calls_total", outcome="breaker_open") == 3
        await svc.aclose()
    run(body)


def test_mllm_max_inflight_applies_per_replica() -> None:
    async def body() -> None:
        a, b = FakeMllm(delay_s=0.3), FakeMllm(delay_s=0.3)
        svc = service([a, b], mllm_max_inflight=2, budget_ms=10)
        outs = [await svc.decide(request(f"car-{i}")) for i in range(6)]
        await asyncio.sleep(0)
        assert (len(a.requests), len(b.requests)) == (2, 2)
        assert [o.fallback_reason for o in outs] == [FallbackReason.MLLM_PENDING] * 4 + \
            [FallbackReason.MLLM_SATURATED] * 2
        assert sample(svc, "dual_aeb_gateway_mllm_inflight") == 4
        assert sample(svc, "dual_aeb_gateway_mllm_replica_inflight", upstream="mllm-1") == 2
        await svc.aclose()
    run(body)


def test_a_stream_keeps_one_call_in_flight_across_replicas() -> None:
    async def body() -> None:
        a, b = FakeMllm(delay_s=0.2), FakeMllm(delay_s=0.2)
        svc = service([a, b], budget_ms=10)
        outs = [await svc.decide(request("car", 0.05 * i)) for i in range(4)]
        assert len(a.requests) + len(b.requests) == 1  # the others joined it
        assert [o.fallback_reason for o in outs] == [FallbackReason.MLLM_PENDING] * 4
        await svc.aclose()
    run(body)


def test_one_client_is_one_replica_and_none_is_the_rule_path() -> None:
    async def body() -> None:
        svc = service(FakeMllm())
        assert [r.name for r in svc.replicas] == ["mllm-0"]
        assert sample(svc, "dual_aeb_gateway_mllm_replica_info", upstream="mllm-0",
                      url="") == 1
        await svc.aclose()
        for nothing in (None, []):
            svc = service(nothing)
            assert len(svc.replicas) == 0
            out = await svc.decide(request("car"))
            assert (out.source, out.fallback_reason) == (Source.RULE, None)
            await svc.aclose()
    run(body)


def test_build_service_makes_one_http_client_per_url() -> None:
    from gateway.app import build_service

    async def body() -> None:
        settings = GatewaySettings(log_path=None, mllm_url="http://127.0.0.1:9,http://h:8103/")
        svc = build_service(settings, rule=FakeRule(), local_rule=LocalRuleClient())
        assert [(r.name, r.url) for r in svc.replicas] == [("mllm-0", "http://127.0.0.1:9"),
                                                           ("mllm-1", "http://h:8103")]
        assert sample(svc, "dual_aeb_gateway_mllm_replica_info", upstream="mllm-1",
                      url="http://h:8103") == 1
        await svc.aclose()
    run(body)
