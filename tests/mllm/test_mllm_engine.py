"""The batcher: the scheduling step with a fake clock, then the async engine on a fake model."""

import asyncio
import threading
import time

import numpy as np
import pytest

from proto import Action, Mode
from services.mllm_aeb.engine import Engine, Ticket, schedule
from services.mllm_aeb.errors import DeadlineExceeded, QueueFull
from services.mllm_aeb.jobs import Job, Result

PIX = np.zeros((1, 3, 4, 4), np.float32)


def ticket(seq, *, mode=Mode.DECISION, arrival=0.0, deadline=None):
    return Ticket(Job(PIX, "", mode), arrival, deadline, seq)


def step(queue, now, busy=False, size=4, wait=0.010):
    return schedule(queue, now, max_batch_size=size, max_wait_s=wait, busy=busy)


def test_waits_for_company_until_max_wait():
    q = [ticket(0, arrival=0.0)]
    first = step(q, 0.001)
    assert first.batch == [] and first.wake_in == pytest.approx(0.009)
    assert step(q, 0.010).batch == q


def test_a_full_batch_leaves_at_once():
    q = [ticket(i) for i in range(5)]
    assert [t.seq for t in step(q, 0.0).batch] == [0, 1, 2, 3]


def test_earliest_deadline_first_and_no_deadline_last():
    q = [ticket(0), ticket(1, deadline=5.0), ticket(2, deadline=1.0), ticket(3)]
    assert [t.seq for t in step(q, 0.0, size=3).batch] == [2, 1, 0]


def test_expired_requests_leave_before_any_batch():
    q = [ticket(0, deadline=0.5), ticket(1, deadline=2.0)]
    s = step(q, 1.0, busy=True)
    assert [t.seq for t in s.expired] == [0] and s.batch == []
    assert s.wake_in == pytest.approx(1.0)  # wakes to expire the next one even while busy


def test_a_batch_holds_the_head_mode_only():
    q = [ticket(0, mode=Mode.SIGNAL, deadline=1.0), ticket(1, mode=Mode.FULL),
         ticket(2, mode=Mode.SIGNAL)]
    assert [t.seq for t in step(q, 0.02).batch] == [0, 2]


def test_an_urgent_head_does_not_wait():
    q = [ticket(0, arrival=0.0, deadline=0.004)]
    assert step(q, 0.001).batch == q


def _fake(calls, delay=0.0):
    def run_batch(jobs):
        calls.append(len(jobs))
        time.sleep(delay)
        return [Result(Action.NORMAL, 0.5) for _ in jobs]
    return run_batch


def test_engine_batches_concurrent_submissions():
    async def main():
        calls = []
        async with Engine(_fake(calls), max_batch_size=8, max_wait_ms=50) as engine:
            now = engine.clock()
            tickets = [engine.submit(Job(PIX, "", Mode.SIGNAL), arrival=now, deadline=None)
                       for _ in range(6)]
            served = await asyncio.gather(*(engine.result(t) for t in tickets))
        return calls, served
    calls, served = asyncio.run(main())
    assert calls == [6] and {s.batch_size for s in served} == {6}


def test_engine_expires_queued_requests_without_computing_them():
    async def main():
        calls = []
        async with Engine(_fake(calls, delay=0.3), max_batch_size=1, max_wait_ms=0) as engine:
            now = engine.clock()
            slow = engine.submit(Job(PIX, "", Mode.FULL), arrival=now, deadline=None)
            await asyncio.sleep(0.05)  # the slow one is computing
            late = engine.submit(Job(PIX, "", Mode.FULL), arrival=engine.clock(),
                                 deadline=engine.clock() + 0.05)
            t0 = time.monotonic()
            with pytest.raises(DeadlineExceeded):
                await engine.result(late)
            expired_after = time.monotonic() - t0
            await engine.result(slow)
        return calls, expired_after
    calls, expired_after = asyncio.run(main())
    assert calls == [1]  # only the slow one ever reached the model
    assert expired_after < 0.2  # answered while the other batch still computed


def test_engine_queue_full_and_cancel():
    async def main():
        calls = []
        gate = threading.Event()

        def blocked(jobs):
            gate.wait(5)
            return _fake(calls)(jobs)

        async with Engine(blocked, max_batch_size=1, max_wait_ms=0, max_queue=2) as engine:
            now = engine.clock()
            first = engine.submit(Job(PIX, "", Mode.SIGNAL), arrival=now, deadline=None)
            await asyncio.sleep(0.02)  # first is computing, the queue is empty
            a = engine.submit(Job(PIX, "", Mode.SIGNAL), arrival=now, deadline=None)
            b = engine.submit(Job(PIX, "", Mode.SIGNAL), arrival=now, deadline=None)
            with pytest.raises(QueueFull):
                engine.submit(Job(PIX, "", Mode.SIGNAL), arrival=now, deadline=None)
            assert engine.cancel(a) and engine.queue_depth == 1
            gate.set()
            await engine.result(first)
            await engine.result(b)
        return calls
    assert asyncio.run(main()) == [1, 1]
