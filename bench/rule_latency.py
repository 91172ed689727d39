"""Rule-AEB latency: core compute time and loopback HTTP round trip by number of agents.

    python -m bench.rule_latency [--agents 0 10 50 100 200] [--repeats 2000] [--http-repeats 1000]

Compute is `assess(scene)` on an already-validated scene (rollout, triggers, decision,
prompt). The round trip is a keep-alive `http.client` connection POSTing the scene's JSON to a live
`dual-aeb serve rule` process on 127.0.0.1, one request at a time: parsing, validation,
compute and serialisation included. Scenes: `bench.scenes.road_scene` (15 steps of 0.2 s),
half of the agents with a 6-point prediction; one column repeats compute with none.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import http.client
import os
import platform
import time
from urllib.parse import urlsplit

import numpy as np

from bench.live import serve
from bench.scenes import road_scene
from services.rule_aeb import assess


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def percentiles(samples: list[float]) -> tuple[float, float]:
    arr = np.asarray(samples) * 1e3
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def time_compute(n_agents: int, repeats: int, predictions: bool = True) -> tuple[float, float]:
    scene = road_scene(n_agents, predictions=predictions)
    for _ in range(50):
        assess(scene)
    samples = []
    gc.disable()
    try:
        for _ in range(repeats):
            start = time.perf_counter()
            assess(scene)
            samples.append(time.perf_counter() - start)
    finally:
        gc.enable()
    return percentiles(samples)


def time_http(url: str, n_agents: int, repeats: int) -> tuple[float, float]:
    """Round trips on one keep-alive connection of the standard library's `http.client`
    (httpx adds about 1 ms of its own per request here, which would be the client's cost)."""
    body = road_scene(n_agents).model_dump_json(exclude_none=True).encode()
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=10)
    headers = {"content-type": "application/json"}

    def post() -> None:
        conn.request("POST", "/v1/assess", body=body, headers=headers)
        response = conn.getresponse()
        response.read()
        if response.status != 200:
            raise RuntimeError(f"status {response.status}")

    samples = []
    try:
        for _ in range(50):
            post()
        for _ in range(repeats):
            start = time.perf_counter()
            post()
            samples.append(time.perf_counter() - start)
    finally:
        conn.close()
    return percentiles(samples)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[0, 10, 50, 100, 200])
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--http-repeats", type=int, default=1000)
    parser.add_argument("--url", default=None, help="a running rule service (default: start one)")
    args = parser.parse_args(argv)

    rows = []
    with contextlib.nullcontext(args.url) if args.url else serve("rule") as url:
        for n in args.agents:
            c50, c99 = time_compute(n, args.repeats)
            k50, _ = time_compute(n, args.repeats, predictions=False)
            h50, h99 = time_http(url, n, args.http_repeats)
            rows.append((n, c50, c99, k50, h50, h99))
    print(f"Rule AEB latency; {machine()}; 15 steps of 0.2 s; road_scene(seed 0)")
    print()
    print("| agents | compute p50 (ms) | compute p99 (ms) | compute p50, no predictions (ms) "
          "| HTTP p50 (ms) | HTTP p99 (ms) |")
    print("|---:|---:|---:|---:|---:|---:|")
    for n, c50, c99, k50, h50, h99 in rows:
        print(f"| {n} | {c50:.3f} | {c99:.3f} | {k50:.3f} | {h50:.3f} | {h99:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
