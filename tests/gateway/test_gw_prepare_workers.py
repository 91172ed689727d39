"""Prepare workers: a body's preparation (validation, digest, rule decision) in other processes,
and the gateway deciding with them: as the loop would, never through the rule service."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from gw_helpers import FRAME, FakeRule, decide_body, free_port, ignored_signals, live
from pydantic import ValidationError

from gateway import prepare_workers
from gateway.clients import LocalRuleClient
from gateway.config import GatewaySettings
from gateway.decision_log import DecisionLog, read_log
from gateway.loop_share import LoopShare
from gateway.prepare import MAX_BUDGET_KEYS, Invalid, Prepared, budget_hint, input_digest, prepare
from gateway.prepare_workers import (
    COST_WINDOW,
    MAX_HELD,
    CostEstimate,
    PrepareWorkers,
    WorkerGone,
    WorkersBusy,
)
from gateway.service import Decided, DecideService
from proto import Action, DecideRequest, DecideResponse, FallbackReason, Limits
from services.common.cpu import custom_slices, slice_ms
from services.common.http import (
    MAX_LISTED_ERRORS,
    Overloaded,
    ServiceError,
    error_detail,
    validate_body,
)
from services.rule_aeb import assess

LIMITS = Limits()


def body(stream: str, t: float, *, ahead_m: float | None = None, frame: str | None = FRAME,
         budget_ms: float | None = 2000.0) -> bytes:
    """A decide body; its budget generous, so that a loaded machine's worker answers in it."""
    return json.dumps(decide_body(stream, t, ahead_m=ahead_m, frame=frame,
                                  budget_ms=budget_ms)).encode()


def crowded_body(stream: str, t: float, agents: int = 256) -> bytes:
    """A body of `agents` cars around the ego: milliseconds to prepare."""
    raw = decide_body(stream, t, budget_ms=2000.0)
    raw["scene"]["agents"] = [
        {"id": f"car-{i}", "category": "vehicle", "x": 5.0 + (i % 32) * 3.0,
         "y": -12.0 + (i // 32) * 3.0, "heading": 0.0, "speed": 5.0, "length": 4.5,
         "width": 1.8} for i in range(agents)]
    return json.dumps(raw).encode()


def slow_body(stream: str, t: float, *, budget_ms: float = 2000.0) -> bytes:
    """A body at the limits: 256 cars with 64-point predictions, 64 drivable-area rings of
    1024 vertices; hundreds of milliseconds to prepare."""
    raw = json.loads(crowded_body(stream, t))
    raw["budget_ms"] = budget_ms
    for agent in raw["scene"]["agents"]:
        agent["prediction"] = [{"t": 0.1 * (k + 1), "x": agent["x"] + 0.5 * (k + 1),
                                "y": agent["y"], "heading": 0.0} for k in range(64)]
    raw["scene"]["drivable_area"] = [
        [[(60.0 + j * 0.01) * math.cos(2 * math.pi * i / 1024),
          (60.0 + j * 0.01) * math.sin(2 * math.pi * i / 1024)] for i in range(1024)]
        for j in range(64)]
    return json.dumps(raw).encode()


def comparable(prepared: Prepared | None) -> Any:
    """A Prepared without the rule's own timings (they differ run to run)."""
    assert prepared is not None
    return prepared._replace(rule=prepared.rule.model_copy(update={"compute_ms": 0.0}))


def alive(pid: int | None) -> bool:
    assert pid is not None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@contextlib.asynccontextmanager
async def started(count: int, **options: Any) -> AsyncIterator[PrepareWorkers]:
    """`count` workers (`digest` off unless given), started on a warm-up body, closed after."""
    workers = PrepareWorkers(count, limits=LIMITS, **{"digest": False, **options})
    await workers.start(body("warm-up", 0.0))
    try:
        yield workers
    finally:
        await workers.aclose()


def run(main: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(main())


async def until(condition: Callable[[], bool], timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "condition not met in time"
        await asyncio.sleep(0.05)


def test_prepare_is_the_request_its_digest_and_its_rule_decision() -> None:
    raw = body("car", 1.5, ahead_m=12.0)
    request = DecideRequest.model_validate_json(raw)
    prepared = prepare(raw, limits=LIMITS, assess=assess, digest=True)
    assert prepared is not None
    assert (prepared.stream_id, prepared.timestamp, prepared.frame, prepared.budget_ms) == (
        "car", 1.5, FRAME, 2000.0)
    want = assess(request.scene)
    assert want.action is not Action.NORMAL  # the car ahead matters
    assert prepared.rule.model_copy(update={"compute_ms": 0.0}) == \
        want.model_copy(update={"compute_ms": 0.0})
    assert prepared.digest == input_digest(request.scene.model_dump_json().encode(), FRAME)
    assert prepare(raw, limits=LIMITS, assess=assess, digest=False).digest is None  # type: ignore[union-attr]


@pytest.mark.parametrize(("raw", "hint"), [
    (body("car", 1.0, budget_ms=20.0), 20.0),
    (body("car", 1.0, budget_ms=None), 50.0),  # none named: the gateway's
    (b'{"budget_ms": 1e1, "scene": {"agents": [{"budget_ms": 30}]}}', 10.0),  # the smallest
    (b'{"budget_ms": -5, "x": {"budget_ms": "7"}}', 50.0),  # none usable
    (rb'{"budget\u005fms": 20, "scene": {}}', 20.0),  # the key spelled with JSON escapes
    (rb'{"\u0062udget\u005Fms": 1.25e1}', 12.5),
    (rb'{"budget\\u005fms": 20}', 50.0),  # an escaped backslash: another key
    (b'{"budget_ms": 1.2.3}', 50.0),  # not a JSON number
])
def test_the_budget_a_body_names_before_it_is_parsed(raw: bytes, hint: float) -> None:
    assert budget_hint(raw, 50.0) == hint


@pytest.mark.parametrize("raw", [
    b'{"stream_id": "car", "timestamp": 1.0}',  # no scene
    b"not json",
    body("car", 1.0).replace(b'{"stream_id"', b'{"stream_id": "other", "stream_id"', 1),
])
def test_prepare_refuses_what_the_route_refuses(raw: bytes) -> None:
    """With the route's own 422 detail, naming the field."""
    refused = prepare(raw, limits=LIMITS, assess=assess, digest=True)
    assert isinstance(refused, Invalid)
    with pytest.raises(ValidationError) as route:
        validate_body(raw, DecideRequest, LIMITS)
    assert refused.detail == error_detail(route.value)


def test_workers_prepare_as_the_loop_does_in_processes_of_their_own() -> None:
    async def main() -> None:
        workers = PrepareWorkers(2, limits=LIMITS, digest=True, max_held=8)
        await workers.start(body("warm-up", 0.0))
        pids = workers.pids
        assert workers.running == 2 and len(set(pids)) == 2 and os.getpid() not in pids
        # in the gateway's session (ranked against it by niceness and policy), each in a
        # process group of its own (a terminal's Ctrl-C does not reach them)
        assert {os.getsid(pid) for pid in pids} == {os.getsid(0)}  # type: ignore[arg-type]
        assert [os.getpgid(pid) for pid in pids] == pids  # type: ignore[arg-type]
        bodies = [body(f"s{i}", float(i), ahead_m=None if i % 3 == 0 else 8.0 + 4 * i)
                  for i in range(8)]
        got = await asyncio.gather(*(workers.prepare(b, timeout_s=30.0) for b in bodies))
        want = [prepare(b, limits=LIMITS, assess=assess, digest=True) for b in bodies]
        assert [comparable(g) for g in got] == [comparable(w) for w in want]
        invalid = await workers.prepare(b"{}", timeout_s=30.0)
        assert isinstance(invalid, Invalid) and ["body", "scene"] in [
            e["loc"] for e in invalid.detail]
        await workers.aclose()
        assert not any(alive(pid) for pid in pids)
        # they left on end-of-file, not killed
        assert [w._proc.returncode for w in workers._workers] == [0, 0]  # type: ignore[union-attr]
    run(main)


def test_a_body_no_busy_worker_could_answer_in_time_is_not_sent() -> None:
    async def main() -> None:
        async with started(1) as workers:
            (worker,) = workers._workers
            assert workers.cost_s() > 0  # measured on the warm-up body
            held = worker.submit(body("held", 1.0), timeout_s=30.0)
            with pytest.raises(WorkersBusy):  # behind the held one, past the time given
                await workers.prepare(body("car", 1.0), timeout_s=workers.cost_s())
            assert worker.outstanding == 1
            await held
    run(main)


def test_an_answer_that_comes_too_late_is_dropped_and_the_next_gets_its_own() -> None:
    async def main() -> None:
        async with started(1, max_held=2) as workers:
            (worker,) = workers._workers
            workers.cost.s = 0.0  # an estimate that proves wrong: the body is sent
            with pytest.raises(TimeoutError):  # (answered after the wait, or skipped)
                await workers.prepare(slow_body("first", 1.0), timeout_s=0.002)
            second = await workers.prepare(body("second", 2.0), timeout_s=30.0)
            assert second is not None and second.stream_id == "second"
            assert worker.outstanding == 0
    run(main)


def test_a_body_goes_to_a_worker_with_room_and_an_idle_one_always_takes_it() -> None:
    async def main() -> None:
        async with started(2, max_held=2) as workers:
            first, other = workers._workers
            held = [first.submit(body(f"held-{i}", 1.0), timeout_s=30.0) for i in range(2)]
            workers.cost.s = 10.0  # an estimate far past any wait
            third = asyncio.ensure_future(workers.prepare(body("third", 1.0), timeout_s=0.5))
            await asyncio.sleep(0)
            assert other.outstanding == 1  # the first one is full: the idle one takes it
            got = await third
            assert got is not None and got.stream_id == "third"
            assert workers.cost.s < 10.0  # the estimate comes down with the answer
            await asyncio.gather(*held)
    run(main)


def test_the_time_one_body_takes_is_where_most_recent_bodies_are() -> None:
    """The median of the last `COST_WINDOW` bodies: a few costly ones (scenes at every cap)
    leave it where the many are; when most bodies cost more, it follows them."""
    cost = CostEstimate()
    assert cost.s == 0.0
    for _ in range(20):
        cost.record(0.001)
    for _ in range(6):
        cost.record(0.1)
    assert cost.s == 0.001
    for _ in range(COST_WINDOW // 2 + 1):
        cost.record(0.05)
    assert cost.s == 0.05


def test_costly_bodies_do_not_keep_the_next_ones_from_the_workers(tmp_path: Path) -> None:
    """Two workers that have prepared a dozen bodies, then four scenes at every cap (each
    hundreds of milliseconds): the time one body takes stays the many bodies', and later
    ones, within a 50 ms budget, are sent to a worker at once as before."""
    async def main() -> None:
        svc, workers = await one_worker_service(tmp_path, GatewaySettings(log_path=None),
                                                count=2)
        for i in range(12):
            assert await workers.prepare(body("car", 0.1 * i), timeout_s=30.0) is not None
        usual = workers.cost_s()
        costly = await asyncio.gather(*(workers.prepare(slow_body("heavy", 1.0),
                                                        timeout_s=30.0) for _ in range(4)))
        assert all(p is not None for p in costly)
        assert workers.cost_s() == pytest.approx(usual, rel=1.0)
        light = [await svc.decide_body(body("car", 2.0 + 0.1 * i, ahead_m=12.0,
                                            budget_ms=50.0)) for i in range(5)]
        await svc.aclose()
        assert all(d is not None and d.response.fallback_reason is None for d in light)
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "ok"}) == 5
    run(main)


def test_a_worker_skips_a_body_nobody_waits_for_any_more() -> None:
    async def main() -> None:
        async with started(1) as workers:
            (worker,) = workers._workers
            before = list(workers.cost._times)
            assert await worker.submit(body("car", 1.0), timeout_s=-1.0) == ("expired", None)
            assert list(workers.cost._times) == before  # a skipped body says nothing of it
            kind, prepared = await worker.submit(body("car", 1.0), timeout_s=30.0)
            assert kind == "ok" and prepared.stream_id == "car"
            workers.cost.s = 60.0  # behind another body it could not answer within 30 s
            first = worker.submit(body("first", 1.0), timeout_s=30.0)
            second = worker.submit(body("second", 1.0), timeout_s=30.0)
            assert (await first)[0] == "ok" and await second == ("expired", None)
    run(main)


async def replaced(workers: PrepareWorkers, pid: int) -> None:
    """The one worker, `pid`, is gone, and the one started in its place prepares a body."""
    await until(lambda: workers.pids[0] != pid and workers.running == 1)
    assert not alive(pid)
    again = await workers.prepare(body("car", 1.0), timeout_s=30.0)
    assert again is not None and again.stream_id == "car"


def test_a_worker_that_dies_fails_its_request_and_is_started_again() -> None:
    async def main() -> None:
        async with started(1) as workers:
            pid = workers.pids[0]
            os.kill(pid, signal.SIGKILL)  # type: ignore[arg-type]
            with pytest.raises(WorkerGone):
                await workers.prepare(body("car", 1.0), timeout_s=30.0)
            await replaced(workers, pid)  # type: ignore[arg-type]
    run(main)


def test_a_worker_that_hangs_is_killed_and_started_again(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(prepare_workers, "HUNG_S", 0.4)

    async def main() -> None:
        async with started(1) as workers:
            pid = workers.pids[0]
            assert pid is not None
            os.kill(pid, signal.SIGSTOP)  # alive, answering nothing
            try:
                with pytest.raises(TimeoutError):
                    await workers.prepare(body("car", 1.0), timeout_s=0.1)
                await replaced(workers, pid)
            finally:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
    run(main)


def test_a_worker_that_keeps_failing_to_start_is_retried_less_and_less_often(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(prepare_workers, "RESTART_DELAY_S", 0.01)
    monkeypatch.setattr(prepare_workers, "RESTART_MAX_S", 0.04)
    delays: list[float] = []

    class RecordedSleeps:  # asyncio as the workers' module sees it, its sleeps recorded
        def __getattr__(self, name: str) -> Any:
            return getattr(asyncio, name)

        @staticmethod
        async def sleep(delay: float) -> None:
            delays.append(delay)
            await asyncio.sleep(delay)

    async def main() -> None:
        async with started(1) as workers:
            (worker,) = workers._workers
            monkeypatch.setattr(prepare_workers, "asyncio", RecordedSleeps())

            async def fail() -> None:
                raise OSError("cannot start")
            monkeypatch.setattr(worker, "start", fail)
            worker.kill()
            await until(lambda: len(delays) >= 5)
            assert delays[:5] == [0.01, 0.02, 0.04, 0.04, 0.04]
            monkeypatch.undo()  # a start that succeeds brings the first delay back
            await until(lambda: workers.running == 1)
    run(main)


async def one_worker_service(tmp_path: Path, settings: GatewaySettings, *,
                             rule: FakeRule | None = None, max_held: int = MAX_HELD,
                             count: int = 1) -> tuple[DecideService, PrepareWorkers]:
    """A service with one prepare worker (or `count`), warmed up, logging to
    `tmp_path / "d.jsonl"`."""
    workers = PrepareWorkers(count, limits=LIMITS, digest=True, max_held=max_held)
    svc = DecideService(settings, rule=rule or FakeRule(), local_rule=LocalRuleClient(),
                        mllm=None,
                        log=DecisionLog(tmp_path / "d.jsonl"), prepare_workers=workers)
    await svc.warm_up(DecideRequest.model_validate_json(body("x", 0.0)).scene)
    return svc, workers


@contextlib.contextmanager
def stopped(pid: int | None) -> Iterator[None]:
    """The process `pid` stopped (SIGSTOP) inside the block, resumed after it."""
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.kill(pid, signal.SIGCONT)


def test_the_service_decides_bodies_with_its_workers_and_falls_back_in_the_loop(
        tmp_path: Path) -> None:
    async def main() -> None:
        rule = FakeRule()  # the rule service's client: must not be called
        svc, workers = await one_worker_service(tmp_path, GatewaySettings(log_path=None),
                                                rule=rule)
        assert svc.health()["prepare_workers"] == {"running": 1, "configured": 1}
        assert svc.health()["status"] == "ready"
        raw = body("car", 1.0, ahead_m=12.0)
        decided = await svc.decide_body(raw)
        assert decided is not None
        want = assess(DecideRequest.model_validate_json(raw).scene)
        assert decided.response.rule.action is want.action is decided.response.action
        assert decided.response.fallback_reason is None
        invalid = await svc.decide_body(b'{"stream_id": "car"}')  # the loop does not parse it
        assert isinstance(invalid, Invalid) and ["body", "timestamp"] in [
            e["loc"] for e in invalid.detail]
        with pytest.raises(ServiceError) as refused:  # another client's stream
            await svc.decide_body(body("car", 1.1), client="someone-else")
        assert refused.value.status == 403
        os.kill(workers.pids[0], signal.SIGKILL)  # type: ignore[arg-type]
        late = await svc.decide_body(body("car", 1.2, ahead_m=12.0))
        assert late is not None
        assert late.response.fallback_reason is FallbackReason.RULE_SERVICE_UNAVAILABLE
        assert late.response.rule.action is want.action
        assert svc.health()["status"] == "degraded"
        await svc.aclose()
        assert rule.calls == 0
        records = read_log(tmp_path / "d.jsonl")
        scene_json = DecideRequest.model_validate_json(raw).scene.model_dump_json().encode()
        assert records[0]["input_sha256"] == input_digest(scene_json, FRAME)
        assert [r["rule"]["in_process"] for r in records] == [False, True]
        metrics = svc.metrics.registry.get_sample_value
        # (the refused body too: its worker answered, the stream refused it)
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "ok"}) == 2
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "error"}) == 1
    run(main)


def test_workers_run_their_niceness_below_the_gateway() -> None:
    """`nice` steps below this process, in its session and so its scheduling group (Linux
    autogroup), where that niceness is what ranks them against the gateway."""
    async def main() -> None:
        own = os.getpriority(os.PRIO_PROCESS, 0)
        async with started(1, nice=3) as workers:
            pid = workers.pids[0]
            assert pid is not None
            assert os.getpriority(os.PRIO_PROCESS, pid) == min(19, own + 3)
            group = Path(f"/proc/{pid}/autogroup")
            if group.exists():
                assert group.read_text() == Path("/proc/self/autogroup").read_text()
            # a process group of its own may write to the gateway's terminal (SIGTTOU
            # ignored, else `stty tostop` would stop it at its first line on stderr)
            assert signal.SIGTTOU in ignored_signals(pid)
            assert await workers.prepare(body("car", 1.0), timeout_s=30.0) is not None
    run(main)


def test_a_short_budget_leaves_no_time_for_a_worker_and_the_loop_decides(
        tmp_path: Path) -> None:
    """The budget the body names bounds the wait: with the gateway's 50 ms a worker answers;
    with 10 ms (5 ms margin, 5 ms reserve) there is no time to send it one, and the loop,
    within a share of its time to spend, decides it itself."""
    async def main() -> None:
        svc, _ = await one_worker_service(tmp_path, GatewaySettings(
            log_path=None, loop_prepare_share=0.25))
        assert await svc.decide_body(body("car", 1.0)) is not None
        short = await svc.decide_body(body("car", 1.1, budget_ms=10.0))
        await svc.aclose()
        assert short is not None
        assert short.response.fallback_reason is FallbackReason.RULE_SERVICE_UNAVAILABLE
        assert [r["rule"]["in_process"] for r in read_log(tmp_path / "d.jsonl")] == [
            False, True]
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "no_time"}) == 1
    run(main)


def test_past_its_share_a_body_with_no_time_to_wait_waits_at_a_worker(
        tmp_path: Path) -> None:
    """By default (no share for the loop) a budget that leaves no time for the usual wait
    (here the reserve is the whole budget) still goes to a worker, until its deadline: the
    loop does not prepare it."""
    async def main() -> None:
        svc, _ = await one_worker_service(tmp_path, GatewaySettings(
            log_path=None, local_rule_reserve_ms=300.0))
        decided = await svc.decide_body(body("car", 1.0, budget_ms=300.0))
        await svc.aclose()
        assert decided is not None and decided.response.fallback_reason is None
        assert [r["rule"]["in_process"] for r in read_log(tmp_path / "d.jsonl")] == [False]
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "queued"}) == 1
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "no_time"}) is None
    run(main)


def test_past_its_share_a_body_already_past_its_deadline_is_shed_unprepared(
        tmp_path: Path) -> None:
    """A budget spent before the body is looked at: shed at once, not prepared in the loop
    (a scene at every cap costs the loop a tenth of a second)."""
    async def main() -> None:
        svc, workers = await one_worker_service(tmp_path, GatewaySettings(log_path=None))
        answered = workers.answered
        with pytest.raises(Overloaded):
            await svc.decide_body(slow_body("heavy", 1.0, budget_ms=1e-6))
        await svc.aclose()
        assert workers.answered == answered  # no worker prepared it either
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "shed"}) == 1
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "no_time"}) is None
    run(main)


async def two_at_once(tmp_path: Path, settings: GatewaySettings
                      ) -> tuple[DecideService, Decided, Decided]:
    """Bodies "a" and "b" at the same time, to a service with one worker that holds one."""
    svc, _ = await one_worker_service(tmp_path, settings, max_held=1)
    first, second = await asyncio.gather(svc.decide_body(body("a", 1.0, ahead_m=12.0)),
                                         svc.decide_body(body("b", 1.0, ahead_m=12.0)))
    await svc.aclose()
    assert first is not None and second is not None
    assert {first.response.fallback_reason, second.response.fallback_reason} == {None}
    return svc, first, second


def in_process_by_stream(tmp_path: Path) -> dict[str, bool]:
    return {r["stream_id"]: r["rule"]["in_process"] for r in read_log(tmp_path / "d.jsonl")}


def test_with_a_share_and_every_worker_busy_the_loop_shares_the_work(tmp_path: Path) -> None:
    """With a share of its time to spend (`loop_prepare_share`; the default is none), one
    worker holding one body: a second body at the same time is prepared by the loop itself,
    the same decision, no fallback reason, nothing queued behind the worker."""
    async def main() -> None:
        svc, first, second = await two_at_once(tmp_path, GatewaySettings(
            log_path=None, loop_prepare_share=0.25))

        def decision(response: DecideResponse) -> DecideResponse:  # without its timings
            return response.model_copy(update={
                "rule": response.rule.model_copy(update={"compute_ms": 0.0}),
                "timings_ms": None})

        assert decision(first.response) == decision(second.response)
        assert in_process_by_stream(tmp_path) == {"a": False, "b": True}
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "busy"}) == 1
    run(main)


def test_past_its_share_the_loop_leaves_a_busy_body_queued_at_a_worker(
        tmp_path: Path) -> None:
    """With the loop's share of preparing spent (by default none is allowed), the body no
    worker had room for waits behind the worker's instead of being prepared in the loop."""
    async def main() -> None:
        svc, _, _ = await two_at_once(tmp_path, GatewaySettings(log_path=None))
        assert in_process_by_stream(tmp_path) == {"a": False, "b": False}
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "queued"}) == 1
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "busy"}) is None
    run(main)


def test_a_body_that_timed_out_at_a_worker_is_waited_for_there_not_sent_again() -> None:
    async def main() -> None:
        async with started(1) as workers:
            sent = workers.send(slow_body("slow", 1.0), timeout_s=30.0)
            with pytest.raises(TimeoutError):
                await sent.answer(0.001)  # hundreds of ms of work: not yet
            assert sent.pending
            prepared = await sent.answer(30.0)  # the same copy, answered
            assert prepared is not None and prepared.stream_id == "slow"
            assert workers.answered == 2  # its warm-up body and this one
            # a copy dropped while it waits is discarded on arrival
            dropped = workers.send(crowded_body("dropped", 1.0), timeout_s=30.0)
            dropped.drop()
            assert not dropped.pending
            assert await workers.prepare(body("next", 1.0), timeout_s=30.0) is not None
            assert workers.answered == 4
    run(main)


def test_past_its_share_a_body_that_timed_out_at_a_worker_is_answered_from_there(
        tmp_path: Path) -> None:
    """Its wait (the 2 s budget less a 1945 ms reserve and the 5 ms margin: 50 ms, less the
    workers' mean) ends before the worker is done with it (hundreds of ms); with the loop's
    share spent, the loop waits for that worker's answer, up to the deadline, instead of
    sending the body again or preparing it itself."""
    async def main() -> None:
        svc, workers = await one_worker_service(tmp_path, GatewaySettings(
            log_path=None, loop_prepare_share=0.0, local_rule_reserve_ms=1945.0))
        decided = await svc.decide_body(slow_body("slow", 1.0))
        answered = workers.answered
        await svc.aclose()
        assert decided is not None and decided.response.fallback_reason is None
        assert answered == 2  # the warm-up body and this one, once
        assert in_process_by_stream(tmp_path) == {"slow": False}
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "queued"}) == 1
    run(main)


def test_past_its_share_a_body_no_worker_prepares_by_its_deadline_is_shed(
        tmp_path: Path) -> None:
    """Its one worker stopped: the body waits there to its deadline, then is shed
    (`Overloaded`, no decision, no log record) instead of being answered late; the worker,
    resumed, skips it and answers the next body."""
    async def main() -> None:
        svc, workers = await one_worker_service(
            tmp_path, GatewaySettings(log_path=None, loop_prepare_share=0.0))
        with stopped(workers.pids[0]):
            with pytest.raises(Overloaded, match="overloaded") as shed:
                await svc.decide_body(body("shed", 1.0, budget_ms=300.0))
        assert shed.value.status == 503 and shed.value.headers == {"Retry-After": "1"}
        answered = workers.answered
        later = await svc.decide_body(body("later", 1.1))
        skipped = workers.answered - answered - 1
        await svc.aclose()
        assert later is not None and later.response.fallback_reason is None
        assert skipped == 1  # the shed body, reached after its time
        assert in_process_by_stream(tmp_path) == {"later": False}
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "shed"}) == 1
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "ok"}) == 1
    run(main)


def test_within_its_share_the_loop_decides_a_body_its_worker_did_not_answer_in_time(
        tmp_path: Path) -> None:
    """The one worker stopped, the loop's share not spent: the timed-out body is prepared in
    the loop as a fallback (`rule_service_unavailable`), within its budget, not shed."""
    async def main() -> None:
        svc, workers = await one_worker_service(
            tmp_path, GatewaySettings(log_path=None, loop_prepare_share=1.0))
        with stopped(workers.pids[0]):
            decided = await svc.decide_body(body("car", 1.0, budget_ms=300.0))
        await svc.aclose()
        assert decided is not None
        assert decided.response.fallback_reason is FallbackReason.RULE_SERVICE_UNAVAILABLE
        assert in_process_by_stream(tmp_path) == {"car": True}
        metrics = svc.metrics.registry.get_sample_value
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "timeout"}) == 1
        assert metrics("dual_aeb_gateway_rule_calls_total", {"outcome": "shed"}) is None
    run(main)


def test_the_loops_share_of_preparing_decays_with_time() -> None:
    share = LoopShare(0.25, window_s=0.25)
    assert not share.over(0.0)
    share.spent(0.05, now=1.0)  # 50 ms of the last ~250 ms: 0.2
    assert share.share(1.0) == pytest.approx(0.2) and not share.over(1.0)
    share.spent(0.02, now=1.0)
    assert share.over(1.0)  # 0.28
    assert share.share(1.25) == pytest.approx(0.28 * math.exp(-1))
    assert not share.over(1.25)


def test_a_live_gateway_with_prepare_workers_needs_no_rule_service(tmp_path: Path) -> None:
    port = free_port()
    dead = free_port()  # nothing listens there: a rule call would fail
    args = ["cli.main", "serve", "gateway", "--host", "127.0.0.1", "--port", str(port),
            "--rule-url", f"http://127.0.0.1:{dead}", "--mllm-url", "", "--prepare-workers", "2",
            "--loop-slice-ms", "0.2", "--log-path", str(tmp_path / "d.jsonl")]
    url = f"http://127.0.0.1:{port}"
    want = assess(DecideRequest.model_validate_json(body("car", 0.0, ahead_m=12.0)).scene)
    with live(args, port, timeout_s=60.0) as proc, httpx.Client(base_url=url) as client:
        ready = client.get("/readyz").json()
        assert ready["prepare_workers"] == {"running": 2, "configured": 2}
        answers = [client.post("/v1/decide", content=body("car", 0.1 * i, ahead_m=12.0),
                               headers={"content-type": "application/json"})
                   for i in range(10)]
        assert {a.status_code for a in answers} == {200}
        assert {a.json()["fallback_reason"] for a in answers} == {None}
        assert {a.json()["rule"]["action"] for a in answers} == {want.action.value}
        bad = client.post("/v1/decide", content=b'{"stream_id": "car", "timestamp": 2.0}',
                          headers={"content-type": "application/json"})
        assert bad.status_code == 422 and ["body", "scene"] in [
            e["loc"] for e in bad.json()["detail"]]
        keys = b",".join(b'"k%d": 0' % i for i in range(20_000))  # as many errors
        many = client.post("/v1/decide", content=b"{" + keys + b"}",
                           headers={"content-type": "application/json"})
        assert many.status_code == 422 and len(many.json()["detail"]) == MAX_LISTED_ERRORS + 1
        children = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
                    .read_text().split()]
        assert len(children) == 2
        if custom_slices():  # the event loop's thread asked for its slice, not its workers
            assert slice_ms(proc.pid) == 0.2
            assert [slice_ms(pid) for pid in children] == [slice_ms()] * 2
    end = time.monotonic() + 10.0  # they leave with the gateway
    while any(alive(pid) for pid in children):
        assert time.monotonic() < end, "prepare workers outlived the gateway"
        time.sleep(0.05)


def test_a_live_gateway_sheds_what_it_cannot_prepare_in_time_with_a_503(tmp_path: Path) -> None:
    """Its one worker stopped and the loop's share nil: the request is answered 503 with
    Retry-After within its budget, not decided late; resumed, the worker decides the next."""
    port = free_port()
    args = ["cli.main", "serve", "gateway", "--host", "127.0.0.1", "--port", str(port),
            "--rule-url", f"http://127.0.0.1:{free_port()}", "--mllm-url", "",
            "--prepare-workers", "1", "--loop-prepare-share", "0",
            "--log-path", str(tmp_path / "d.jsonl")]
    json_type = {"content-type": "application/json"}
    with live(args, port, timeout_s=60.0) as proc, \
            httpx.Client(base_url=f"http://127.0.0.1:{port}") as client:
        worker, = (int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
                   .read_text().split())
        with stopped(worker):
            shed = client.post("/v1/decide", content=body("car", 0.0, budget_ms=300.0),
                               headers=json_type)
        decided = client.post("/v1/decide", content=body("car", 0.1), headers=json_type)
        metrics = client.get("/metrics").text
    assert shed.status_code == 503 and shed.headers["retry-after"] == "1"
    assert shed.json()["detail"].startswith("overloaded")
    assert decided.status_code == 200 and decided.json()["fallback_reason"] is None
    assert [r["timestamp"] for r in read_log(tmp_path / "d.jsonl")] == [0.1]
    assert 'dual_aeb_gateway_rule_calls_total{outcome="shed"} 1.0' in metrics


def test_the_budget_hint_reads_only_the_first_keys() -> None:
    """A body naming `budget_ms` more often than a valid one can (once) is read for its first
    `MAX_BUDGET_KEYS` only: a hundred thousand keys cost the loop no more than a few."""
    keys = b",".join(b'"budget_ms": %d' % (100 - i) for i in range(MAX_BUDGET_KEYS + 1))
    assert budget_hint(b"{" + keys + b"}", 50.0) == 100 - (MAX_BUDGET_KEYS - 1)
