"""The open-loop client against scripted servers: latency counts from the intended send
time, so a server that falls behind, or a client that is late sending, shows in full."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest

from bench.loadtest.client import Load, clock, drive
from bench.loadtest.scenes import Layout, Scenery
from bench.loadtest.schedule import Stream
from bench.loadtest.stats import RunStats

ANSWER = json.dumps({"source": "rule", "fallback_reason": "mllm_saturated",
                     "mllm": {"model": "m"}}).encode()
LAYOUT = Layout("clear", 0)
SCENERY = Scenery({LAYOUT: [b',"scene":{},"frame":"x"}']}, {LAYOUT: [1]})


async def _server(service_s: float, serial: bool, exact: bool = False
                  ) -> tuple[asyncio.Server, list[bytes]]:
    """Answers every POST after `service_s`; `serial`: one request at a time in all;
    `exact`: waits by `time.sleep` (an event loop's timer may fire early), blocking the
    loop."""
    lock = asyncio.Lock()
    bodies: list[bytes] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                length = int(head.lower().split(b"content-length: ")[1].split(b"\r\n")[0])
                bodies.append(await reader.readexactly(length))
                if exact:
                    time.sleep(service_s)
                elif serial:
                    async with lock:
                        await asyncio.sleep(service_s)
                else:
                    await asyncio.sleep(service_s)
                writer.write(b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\n"
                             b"content-length: " + str(len(ANSWER)).encode() + b"\r\n\r\n"
                             + ANSWER)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    return server, bodies


def _load(hz: float, duration_s: float) -> Load:
    times = [np.arange(0.0, duration_s - 1e-9, 1.0 / hz)]
    stream = Stream(index=0, id="lt-test-0", kind="clear", layout=0, phase_s=0.0)
    return Load(streams=[stream], times=times, layouts={"clear": [LAYOUT]}, budget_ms=50.0)


async def _drive(load: Load, service_s: float, serial: bool, block: tuple[float, float] | None
                 = None, exact: bool = False) -> tuple[RunStats, list[bytes]]:
    server, bodies = await _server(service_s, serial, exact)
    port = server.sockets[0].getsockname()[1]
    stats = RunStats(load.budget_ms, ("hazard", "clear"))
    loop = asyncio.get_running_loop()
    start = clock() + 0.05
    if block is not None:  # the client's own loop stalls, as a GC pause or a busy CPU would
        loop.call_later(start + block[0] - clock(), time.sleep, block[1] - block[0])
    try:
        await drive(f"http://127.0.0.1:{port}", load, SCENERY, stats, start=start, timeout_s=5)
    finally:
        server.close()
        await server.wait_closed()
    return stats, bodies


def test_a_server_that_falls_behind_shows_its_backlog_in_full() -> None:
    # 100 requests/s for 0.5 s at a server that serves one every 30 ms: the last answer
    # leaves at least 50 x 30 ms = 1.5 s after the start, at most 0.5 s after its send time
    # was due, so it is >= 1 s late; a closed-loop client would have seen 30 ms each time.
    stats, bodies = asyncio.run(_drive(_load(100.0, 0.5), 0.03, serial=True))
    all_ = stats.kinds["all"]
    assert len(bodies) == 50 and all_.latency.count == 50
    assert all_.latency.max_ms >= 950
    # the answer finishing at 30 j ms is at least 30 j - 500 ms after its intended time:
    # every j >= 20 is past budget + 10 ms
    assert all_.late >= 31 and all_.over_budget >= all_.late
    assert all_.send_lag.percentile_ms(90) < 200  # it was the server, not the client
    assert all_.sources == {"rule": 50} and all_.fallback_reasons == {"mllm_saturated": 50}


def test_on_uvloop_latency_counts_in_microseconds_and_never_before_the_send() -> None:
    # uvloop's own clock counts whole milliseconds and its timers fire up to 0.5 ms early:
    # read on it, every latency would be a whole number of milliseconds, and some answers
    # from a server that takes 5 ms would read 4 ms
    uvloop = pytest.importorskip("uvloop")
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        stats, _ = runner.run(_drive(_load(100.0, 1.0), 0.005, serial=False, exact=True))
    latencies = stats.by_stream["lt-test-0"]
    assert len(latencies) == 100
    assert min(latencies) >= 0.005  # from the actual send when a timer fired early
    assert sum(abs(x * 1e3 - round(x * 1e3)) > 0.01 for x in latencies) > 50


def test_a_client_late_sending_counts_its_lateness() -> None:
    # the client's loop stalls from 0.2 s to 0.4 s: requests due then leave at 0.4 s and
    # their latency counts from when they were due
    stats, bodies = asyncio.run(_drive(_load(100.0, 0.6), 0.0, serial=False,
                                       block=(0.2, 0.4)))
    all_ = stats.kinds["all"]
    assert len(bodies) == 60 and all_.latency.count == 60
    assert all_.send_lag.max_ms >= 150
    assert all_.latency.max_ms >= all_.send_lag.max_ms
    assert all_.late >= 10  # those due before 0.34 s are > 60 ms late at least


def test_the_stream_clock_and_id_go_into_every_request() -> None:
    stats, bodies = asyncio.run(_drive(_load(50.0, 0.2), 0.0, serial=False))
    sent = [json.loads(body) for body in bodies]
    assert [b["stream_id"] for b in sent] == ["lt-test-0"] * 10
    assert sorted(b["timestamp"] for b in sent) == [round(0.02 * i, 6) for i in range(10)]
    assert {b["budget_ms"] for b in sent} == {50.0}
    assert stats.kinds["clear"].models == {"m": 10} and stats.kinds["hazard"].sources == {}
    # each answer also counts in its own stream's tail
    assert list(stats.by_stream) == ["lt-test-0"] and len(stats.by_stream["lt-test-0"]) == 10


def test_a_dead_server_is_counted_as_failures_not_answers() -> None:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    stats = RunStats(50.0, ("hazard", "clear"))
    asyncio.run(drive(f"http://127.0.0.1:{port}", _load(50.0, 0.1), SCENERY, stats))
    all_ = stats.kinds["all"]
    assert all_.latency.count == 0
    assert sum(all_.errors.values()) == 5 and "ConnectionRefusedError" in all_.errors
