"""The dynamic batcher: a queue, a pure scheduling step, compute on a worker thread.

`schedule(queue, now, ...)` decides, from the queue and the clock alone, which requests are
past their deadline (answered 504 before any compute) and which batch to run next:

- earliest deadline first (no deadline sorts last; ties by arrival);
- a batch holds requests of the head's mode, at most `max_batch_size`, in that order;
- it leaves when full, when its oldest request has waited `max_wait_s`, or at once when
  waiting that long would pass the head's deadline;
- one batch computes at a time; meanwhile the step still expires queued requests.

`Engine` runs that step in an asyncio task, hands batches to one worker thread (the event loop
stays free), and resolves each request's future. A request dropped by `cancel` (its client
went away) leaves the queue before it costs compute.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from proto import Mode

from .errors import ClientDisconnected, DeadlineExceeded, EngineClosed, ModelFailure, QueueFull
from .jobs import Job, Result
from .metrics import MLLMMetrics

__all__ = ["Engine", "Served", "Step", "Ticket", "schedule"]

RunBatch = Callable[[list[Job]], list[Result]]


@dataclass(eq=False)
class Ticket:
    """A queued request."""

    job: Job
    arrival: float  # [s] clock at receipt
    deadline: float | None  # [s] clock; None: no deadline
    seq: int
    future: asyncio.Future | None = field(default=None, repr=False)

    @property
    def mode(self) -> Mode:
        return self.job.mode

    def sort_key(self) -> tuple[float, int]:
        return (self.deadline if self.deadline is not None else math.inf, self.seq)


@dataclass(frozen=True)
class Step:
    expired: list[Ticket]
    batch: list[Ticket]
    wake_in: float | None  # [s] until the next step is due; None: only on a new event


def schedule(queue: Sequence[Ticket], now: float, *, max_batch_size: int, max_wait_s: float,
             busy: bool) -> Step:
    """One scheduling decision (pure; see the module docstring)."""
    expired = [t for t in queue if t.deadline is not None and t.deadline <= now]
    live = sorted((t for t in queue if t.deadline is None or t.deadline > now),
                  key=Ticket.sort_key)
    deadlines = [t.deadline for t in live if t.deadline is not None]
    next_deadline = min(deadlines) if deadlines else None
    if busy or not live:
        return Step(expired, [], None if next_deadline is None else next_deadline - now)
    head = live[0]
    batch = [t for t in live if t.mode is head.mode][:max_batch_size]
    due = min(t.arrival for t in batch) + max_wait_s
    urgent = head.deadline is not None and head.deadline <= due
    if len(batch) >= max_batch_size or now >= due or urgent:
        return Step(expired, batch, 0.0)
    wake = due if next_deadline is None else min(due, next_deadline)
    return Step(expired, [], max(0.0, wake - now))


@dataclass(frozen=True)
class Served:
    """A request's result and how it was served."""

    result: Result
    batch_size: int
    queue_s: float  # [s] receipt to the start of compute
    compute_s: float  # [s] the batch's model time


class Engine:
    """Async front of the batcher. Use as `async with Engine(...) as engine:`."""

    def __init__(self, run_batch: RunBatch, *, max_batch_size: int = 8,
                 max_wait_ms: float = 5.0, max_queue: int = 64,
                 clock: Callable[[], float] = time.monotonic,
                 metrics: MLLMMetrics | None = None) -> None:
        self._run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_ms / 1000.0
        self.max_queue = max_queue
        self.clock = clock
        self.metrics = metrics if metrics is not None else MLLMMetrics()
        self._queue: list[Ticket] = []
        self._seq = itertools.count()
        self._wake = asyncio.Event()
        self._busy: asyncio.Future | None = None
        self._task: asyncio.Task | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._closed = False
        self.batches_run = 0

    async def __aenter__(self) -> Engine:
        self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def start(self) -> None:
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mllm-compute")
        self._task = asyncio.get_running_loop().create_task(self._loop(), name="mllm-batcher")

    async def close(self) -> None:
        self._closed = True
        for ticket in self._queue:
            self._fail(ticket, EngineClosed("the MLLM service is shutting down"), "error")
        self._queue.clear()
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        if self._busy is not None:
            try:
                await asyncio.shield(self._busy)
            except Exception:  # noqa: BLE001 - its tickets got the error already
                pass
        if self._executor is not None:
            self._executor.shutdown(wait=True)

    @property
    def queue_depth(self) -> int:
        return len(self._queue)

    # ---- requests ----------------------------------------------------------------------

    def submit(self, job: Job, *, arrival: float, deadline: float | None) -> Ticket:
        """Queue a job; raises QueueFull (503) when `max_queue` are waiting."""
        if self._closed:
            raise EngineClosed("the MLLM service is shutting down")
        if len(self._queue) >= self.max_queue:
            self.metrics.outcome(job.mode.value, "queue_full")
            raise QueueFull(f"{len(self._queue)} requests are queued (max_queue); retry later")
        ticket = Ticket(job, arrival, deadline, next(self._seq),
                        asyncio.get_running_loop().create_future())
        self._queue.append(ticket)
        self.metrics.queue_depth.set(len(self._queue))
        self._wake.set()
        return ticket

    async def result(self, ticket: Ticket) -> Served:
        assert ticket.future is not None
        return await asyncio.shield(ticket.future)

    def cancel(self, ticket: Ticket) -> bool:
        """Drop a still-queued ticket (its client left). False if it is computing or done."""
        if ticket in self._queue:
            self._queue.remove(ticket)
            self.metrics.queue_depth.set(len(self._queue))
            self._fail(ticket, ClientDisconnected("the client disconnected while queued"),
                       "disconnected")
            return True
        return False

    # ---- the loop ----------------------------------------------------------------------

    def _fail(self, ticket: Ticket, exc: Exception, outcome: str) -> None:
        self.metrics.outcome(ticket.mode.value, outcome)
        if ticket.future is not None and not ticket.future.done():
            ticket.future.set_exception(exc)

    async def _loop(self) -> None:
        while True:
            now = self.clock()
            step = schedule(self._queue, now, max_batch_size=self.max_batch_size,
                            max_wait_s=self.max_wait_s, busy=self._busy is not None)
            for ticket in step.expired:
                self._queue.remove(ticket)
                waited = (now - ticket.arrival) * 1000
                self._fail(ticket, DeadlineExceeded(
                    f"deadline passed after {waited:.0f} ms in the queue, before any compute; "
                    "raise deadline_ms or use mode 'signal'"), "deadline")
            if step.batch:
                for ticket in step.batch:
                    self._queue.remove(ticket)
                self._busy = asyncio.ensure_future(self._compute(step.batch, now))
                self._busy.add_done_callback(self._compute_done)
            self.metrics.queue_depth.set(len(self._queue))
            if step.batch or step.expired:
                continue
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), timeout=step.wake_in)
            except TimeoutError:
                pass

    def _compute_done(self, _: asyncio.Future) -> None:
        self._busy = None
        self._wake.set()

    async def _compute(self, batch: list[Ticket], started: float) -> None:
        loop = asyncio.get_running_loop()
        jobs = [t.job for t in batch]
        t0 = time.perf_counter()
        try:
            results = await loop.run_in_executor(self._executor, self._run_batch, jobs)
        except Exception as exc:  # noqa: BLE001 - every ticket of the batch gets it
            for ticket in batch:
                self._fail(ticket, ModelFailure(f"the model failed on a batch: {exc!r}"),
                           "error")
            return
        compute_s = time.perf_counter() - t0
        self.batches_run += 1
        mode = batch[0].mode.value
        self.metrics.batch_size.labels(mode=mode).observe(len(batch))
        done = self.clock()
        for ticket, result in zip(batch, results, strict=True):
            queue_s = max(0.0, started - ticket.arrival)
            self.metrics.queue_seconds.labels(mode=mode).observe(queue_s)
            self.metrics.compute_seconds.labels(mode=mode).observe(compute_s)
            if ticket.deadline is not None and done > ticket.deadline:
                self._fail(ticket, DeadlineExceeded(
                    f"deadline passed during compute ({compute_s * 1000:.0f} ms for a batch "
                    f"of {len(batch)}); raise deadline_ms or use mode 'signal'"), "deadline")
                continue
            self.metrics.outcome(mode, "ok")
            if ticket.future is not None and not ticket.future.done():
                ticket.future.set_result(Served(result, len(batch), queue_s, compute_s))
