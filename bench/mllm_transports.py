"""The gateway's MLLM call on each of its clients: `HttpMllmClient(client="fast")`
(gateway.http11) against `client="httpx"`.

    python -m bench.mllm_transports [--calls 300] [--rounds 6] [--frames 5] [--out r.json]

Starts the fake MLLM (`python -m gateway.fakes mllm`, answering at once: the model's time is
not what is compared) on 127.0.0.1 and, in one asyncio loop like the gateway's, sends the
same `InferRequest` (`--frames` rendered 96 px load-test frames and a rule decision's
AEB-Prompt, as the gateway's window carries) through each client in turn, one call at a time
on a warm keep-alive connection, then `--batch` calls at once, as the verdicts of one MLLM
batch come back together. Each round runs both clients in a new random order. Reported per
client: wall time per call (p50, p99), the client process's CPU per call (what the gateway's
event loop pays, beside every request it is answering) and the CPU of one batch of calls.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import statistics
import time
from pathlib import Path

from bench.gateway_latency import pct
from bench.live import free_port, live
from bench.machine import machine
from gateway.clients import MLLM_CLIENTS, HttpMllmClient
from proto import InferRequest

FRAME_SIZE = 96


def infer_request(frames: int) -> InferRequest:
    """A window of `frames` load-test frames (the hazard layout's, 0.4 s apart, as the
    gateway's window spaces them) with a rule decision's AEB-Prompt."""
    from bench.loadtest.scenes import SCENE_STEP_S, Layout, build_scenery

    layout = Layout("hazard", 0)
    scenery = build_scenery([layout], frame_size=FRAME_SIZE, frame_hz=2.5)
    window = [json.loads(b'{"t":0' + scenery.tail(layout, 0.4 * k + SCENE_STEP_S / 2))["frame"]
              for k in range(frames)]
    return InferRequest(stream_id="bench", frames=window, aeb_prompt=(
        "Initial decision: A collision with vehicle-1 is expected in 1.2 seconds, and I "
        "decide to brake hard."))


async def measure(base: str, request: InferRequest, calls: int, rounds: int, batch: int,
                  seed: int) -> dict:
    clients = {name: HttpMllmClient(base, client=name, max_connections=batch)
               for name in MLLM_CLIENTS}
    rng = random.Random(seed)
    wall: dict[str, list[float]] = {name: [] for name in clients}
    cpu: dict[str, list[float]] = {name: [] for name in clients}
    batch_cpu: dict[str, list[float]] = {name: [] for name in clients}
    try:
        for client in clients.values():  # warm: pooled connections and first-use work
            await client.warm_up()
            for _ in range(10):
                await asyncio.gather(*(client.infer(request, timeout_s=2.0)
                                       for _ in range(batch)))
        for _ in range(rounds):
            order = list(clients)
            rng.shuffle(order)
            for name in order:
                client = clients[name]
                c0 = time.process_time()
                for _ in range(calls):
                    t = time.perf_counter()
                    await client.infer(request, timeout_s=2.0)
                    wall[name].append((time.perf_counter() - t) * 1e3)
                cpu[name].append((time.process_time() - c0) * 1e3 / calls)
                c0 = time.process_time()
                for _ in range(calls // batch):
                    await asyncio.gather(*(client.infer(request, timeout_s=2.0)
                                           for _ in range(batch)))
                batch_cpu[name].append((time.process_time() - c0) * 1e3 / (calls // batch))
    finally:
        for client in clients.values():
            await client.aclose()

    return {name: {"p50_ms": statistics.median(wall[name]), "p99_ms": pct(wall[name], 0.99),
                   "cpu_ms_per_call": statistics.median(cpu[name]),
                   "cpu_ms_per_call_range": [min(cpu[name]), max(cpu[name])],
                   "cpu_ms_per_batch": statistics.median(batch_cpu[name])}
            for name in clients}


def table(results: dict, batch: int) -> str:
    rows = [f"| client | p50 [ms] | p99 [ms] | client CPU [ms/call] (range over rounds) | "
            f"client CPU [ms] per {batch} calls at once |", "|---|---|---|---|---|"]
    for name, r in results.items():
        lo, hi = r["cpu_ms_per_call_range"]
        rows.append(f"| {name} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} | "
                    f"{r['cpu_ms_per_call']:.3f} ({lo:.3f} .. {hi:.3f}) | "
                    f"{r['cpu_ms_per_batch']:.3f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=300, help="calls per client per round")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--frames", type=int, default=5, help="frames in the window (the "
                        "gateway's window_frames)")
    parser.add_argument("--batch", type=int, default=4, help="calls at once (one MLLM batch)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="results as JSON")
    args = parser.parse_args(argv)
    request = infer_request(args.frames)
    size = len(request.model_dump_json())
    port = free_port()
    with live(["gateway.fakes", "mllm", "--port", str(port), "--behaviour", "healthy"], port):
        results = asyncio.run(measure(f"http://127.0.0.1:{port}", request, args.calls,
                                      args.rounds, args.batch, args.seed))
    print(f"MLLM call, {args.frames} frames of {FRAME_SIZE} px ({size} bytes), {args.calls} "
          f"calls x {args.rounds} rounds per client\nmachine: {machine(load=True)}\n")
    print(table(results, args.batch))
    if args.out:
        args.out.write_text(json.dumps({"machine": machine(load=True), "frames": args.frames,
                                        "batch": args.batch, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
