"""The gateway's rule-service call on each HTTP client: the hand-written one against the
maintained libraries.

    python -m bench.rule_transports [--calls 400] [--rounds 6] [--agents 12] [--out r.json]

Starts the rule service (`dual-aeb serve rule`) on 127.0.0.1 and, in one asyncio loop like
the gateway's, POSTs the same `/v1/assess` body (a seeded road scene) through each client in
turn, one call at a time on a warm keep-alive connection:

    http11        gateway.http11.Http11Pool (the gateway's `rule_client = fast`)
    httpx         httpx.AsyncClient as `HttpRuleClient` builds it (`rule_client = httpx`)
    httpx-tuned   httpx.AsyncClient on an explicit AsyncHTTPTransport (no retries, no
                  environment proxies, HTTP/1.1 only, headers set once)
    httpcore      httpcore.AsyncConnectionPool, the connection pool under httpx, called direct
    aiohttp       aiohttp.ClientSession on a keep-alive TCPConnector (skipped if not installed)

Each round runs every client for `--calls` calls in a new random order, so that the load of
the moment falls on all of them. Reported per client: wall time per call from send to parsed
body (p50, p90, p99; the rule service's own compute is in every row alike), the client
process's CPU time per call (what the gateway's own core pays, on an edge box the scarce
part), and p50 minus http11's p50 per round (median and range over the rounds).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import statistics
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import httpx

from bench.gateway_latency import pct
from bench.live import serve
from bench.machine import machine
from bench.scenes import road_scene
from gateway.http11 import Http11Pool

HEADERS = {"content-type": "application/json"}
Post = Callable[[bytes], Awaitable[bytes]]


async def _clients(base: str) -> tuple[dict[str, Post], list[Callable[[], Awaitable[object]]]]:
    """name -> post(body) -> response body, and what closes them."""
    url = base + "/v1/assess"
    pool = Http11Pool(base, max_connections=8)
    plain = httpx.AsyncClient(limits=httpx.Limits(max_connections=8,
                                                  max_keepalive_connections=8),
                              headers=HEADERS)
    tuned = httpx.AsyncClient(
        transport=httpx.AsyncHTTPTransport(retries=0, http1=True, http2=False,
                                           limits=httpx.Limits(max_connections=8,
                                                               max_keepalive_connections=8)),
        headers=HEADERS, trust_env=False, follow_redirects=False, timeout=None)
    import httpcore

    core = httpcore.AsyncConnectionPool(max_connections=8, http1=True, http2=False)
    core_headers = [(b"content-type", b"application/json")]

    async def via_http11(body: bytes) -> bytes:
        status, content = await pool.post("/v1/assess", body)
        assert status == 200, status
        return content

    def via_httpx(client: httpx.AsyncClient) -> Post:
        async def post(body: bytes) -> bytes:
            response = await client.post(url, content=body, timeout=1.0)
            assert response.status_code == 200, response.status_code
            return response.content
        return post

    async def via_httpcore(body: bytes) -> bytes:
        response = await core.request("POST", url, headers=core_headers, content=body)
        assert response.status == 200, response.status
        return response.content

    clients: dict[str, Post] = {"http11": via_http11, "httpx": via_httpx(plain),
                                "httpx-tuned": via_httpx(tuned), "httpcore": via_httpcore}
    closers: list[Callable[[], Awaitable[object]]] = [pool.aclose, plain.aclose, tuned.aclose,
                                                      core.aclose]
    try:
        import aiohttp
    except ImportError:
        pass
    else:
        session = aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=8),
                                        headers=HEADERS)

        async def via_aiohttp(body: bytes) -> bytes:
            async with session.post(url, data=body) as response:
                assert response.status == 200, response.status
                return await response.read()

        clients["aiohttp"] = via_aiohttp
        closers.append(session.close)
    return clients, closers


async def measure(base: str, body: bytes, calls: int, rounds: int, seed: int) -> dict:
    clients, closers = await _clients(base)
    rng = random.Random(seed)
    wall: dict[str, list[float]] = {name: [] for name in clients}
    cpu: dict[str, list[float]] = {name: [] for name in clients}
    added: dict[str, list[float]] = {name: [] for name in clients}
    expected = None
    try:
        for post in clients.values():  # warm: a pooled connection and first-use work
            for _ in range(20):
                answer = json.loads(await post(body))
                answer.pop("compute_ms")
                expected = expected or answer
                assert answer == expected, "every client must get the same decision"
        for _ in range(rounds):
            order = list(clients)
            rng.shuffle(order)
            p50: dict[str, float] = {}
            for name in order:
                post, samples = clients[name], []
                c0 = time.process_time()
                for _ in range(calls):
                    t = time.perf_counter()
                    await post(body)
                    samples.append((time.perf_counter() - t) * 1e3)
                cpu[name].append((time.process_time() - c0) * 1e3 / calls)
                wall[name] += samples
                p50[name] = statistics.median(samples)
            for name in clients:
                added[name].append(p50[name] - p50["http11"])
    finally:
        for close in closers:
            await close()
    return {name: {"p50_ms": statistics.median(wall[name]), "p90_ms": pct(wall[name], 0.9),
                   "p99_ms": pct(wall[name], 0.99),
                   "cpu_ms_per_call": statistics.median(cpu[name]),
                   "p50_minus_http11_ms": statistics.median(added[name]),
                   "p50_minus_http11_range_ms": [min(added[name]), max(added[name])]}
            for name in clients}


def table(results: dict) -> str:
    rows = ["| client | p50 [ms] | p90 [ms] | p99 [ms] | client CPU [ms/call] | p50 - http11 "
            "[ms] (range over rounds) |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        lo, hi = r["p50_minus_http11_range_ms"]
        rows.append(f"| {name} | {r['p50_ms']:.3f} | {r['p90_ms']:.3f} | {r['p99_ms']:.3f} | "
                    f"{r['cpu_ms_per_call']:.3f} | {r['p50_minus_http11_ms']:+.3f} "
                    f"({lo:+.3f} .. {hi:+.3f}) |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=400, help="calls per client per round")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--agents", type=int, default=12, help="agents in the scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="results as JSON")
    args = parser.parse_args(argv)
    body = road_scene(args.agents, seed=args.seed).model_dump_json(exclude_none=True).encode()
    with serve("rule") as base:
        results = asyncio.run(measure(base, body, args.calls, args.rounds, args.seed))
    print(f"rule-service call, {args.agents} agents ({len(body)} bytes), {args.calls} calls x "
          f"{args.rounds} rounds per client\nmachine: {machine(load=True)}\n")
    print(table(results))
    if args.out:
        args.out.write_text(json.dumps({"machine": machine(load=True), "agents": args.agents,
                                        "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
