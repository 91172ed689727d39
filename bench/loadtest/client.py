"""The open-loop client: every request leaves at its intended time, whatever the answers
before it did, and its latency counts from that intended time.

One keep-alive connection pool per stream (`gateway.http11.Http11Pool`, the gateway's own
light HTTP/1.1 client: httpx costs about 1 ms of client CPU per request, which on a small
machine would load the very CPU being measured). A stream whose previous request is still
out opens another connection instead of waiting, as an AD stack on its own clock would
send. If the client itself is late (the event loop busy, the pool's limit reached), the
lateness is part of the latency, and is reported on its own as the send lag.

Times are on `clock` (`time.perf_counter`), not the event loop's: uvloop's `loop.time()`
counts whole milliseconds, and its timers fire up to half a millisecond early. A request
sent before its intended time counts from when it left, so an early timer never shortens a
latency.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gateway.http11 import Http11Pool, HttpProtocolError

from .scenes import Layout, Scenery
from .schedule import Stream
from .stats import RunStats

__all__ = ["Load", "clock", "drive", "request_head"]

CONNECTIONS_PER_STREAM = 16
clock = time.perf_counter  # [s] the load test's clock: intended and actual send, answer


@dataclass(frozen=True)
class Load:
    """One run: its streams, each one's intended send times [s from the start], the scene
    layout each drives through, the answer budget sent with every request, and the warm-up:
    requests intended before `warmup_s` are sent alike but recorded apart."""

    streams: list[Stream]
    times: list[np.ndarray]
    layouts: dict[str, list[Layout]]  # kind -> its layouts
    budget_ms: float
    warmup_s: float = 0.0

    @property
    def requests(self) -> int:
        return int(sum(len(t) for t in self.times))


def request_head(stream_id: str, timestamp: float, budget_ms: float) -> bytes:
    """The request body up to the scene: the stream clock is the intended send time."""
    return (b'{"stream_id":"' + stream_id.encode() + b'","timestamp":'
            + repr(round(timestamp, 6)).encode() + b',"budget_ms":'
            + repr(float(budget_ms)).encode())


async def drive(url: str, load: Load, scenery: Scenery, stats: RunStats, *,
                warmup: RunStats | None = None, start: float | None = None,
                timeout_s: float = 10.0,
                on_done: Callable[[], object] | None = None) -> dict:
    """Send `load` to the gateway at `url` and record every answer in `stats` (those of
    the warm-up in `warmup`, else nowhere); returns the client's own account of how long
    the schedule and the drain took. `start`: the schedule's zero on `clock` (default 50 ms
    from now); `on_done` is called after each request (a progress bar)."""
    loop = asyncio.get_running_loop()
    pools = [Http11Pool(url, max_connections=CONNECTIONS_PER_STREAM) for _ in load.streams]
    pending: set[asyncio.Task] = set()
    budget = load.budget_ms

    async def one(stream: Stream, pool: Http11Pool, t: float, intended: float) -> None:
        record = stats if t >= load.warmup_s else warmup
        layout = load.layouts[stream.kind][stream.layout]
        body = request_head(stream.id, t, budget) + scenery.tail(layout, stream.phase_s + t)
        sent = clock()
        lag = sent - intended
        try:
            async with asyncio.timeout(intended + timeout_s - sent):
                status, payload = await pool.post("/v1/decide", body)
            latency = clock() - min(intended, sent)
        except TimeoutError:
            if record is not None:
                record.failure(stream.kind, "no_answer")
            return
        except (OSError, asyncio.IncompleteReadError, HttpProtocolError) as exc:
            if record is not None:
                record.failure(stream.kind, type(exc).__name__)
            return
        finally:
            if on_done is not None:
                on_done()
        if record is None:
            return
        if status != 200:
            record.failure(stream.kind, f"http_{status}")
            return
        try:
            answer = json.loads(payload)
            source = str(answer["source"])
        except (ValueError, KeyError, TypeError):
            record.failure(stream.kind, "bad_answer")
            return
        reason = answer.get("fallback_reason")
        verdict = answer.get("mllm")
        model = verdict.get("model") if isinstance(verdict, dict) else None
        timings = answer.get("timings_ms")
        total_ms = timings.get("total") if isinstance(timings, dict) else None
        record.answer(stream.kind, latency, lag, source,
                      None if reason is None else str(reason), model, intended=intended,
                      stream=stream.id, gateway_s=total_ms / 1e3
                      if isinstance(total_ms, int | float) and total_ms >= 0 else None)

    async def run_stream(stream: Stream, times: np.ndarray, pool: Http11Pool,
                         start: float) -> None:
        for t in times.tolist():
            intended = start + t
            delay = intended - clock()
            if delay > 0:
                await asyncio.sleep(delay)
            task = loop.create_task(one(stream, pool, t, intended))
            pending.add(task)
            task.add_done_callback(pending.discard)

    if start is None:
        start = clock() + 0.05  # every stream's schedule laid out before the first send
    try:
        await asyncio.gather(*(run_stream(s, t, p, start)
                               for s, t, p in zip(load.streams, load.times, pools,
                                                  strict=True)))
        scheduled = clock() - start
        while pending:
            await asyncio.gather(*list(pending), return_exceptions=True)
    finally:
        for task in list(pending):
            task.cancel()
        for pool in pools:
            await pool.aclose()
    return {"schedule_s": round(scheduled, 3), "drained_s": round(clock() - start, 3)}
