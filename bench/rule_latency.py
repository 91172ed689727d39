"""Rule-AEB latency: core compute time and loopback HTTP round trip by number of agents.

    python -m bench.rule_latency [--agents 0 10 50 100 200] [--repeats 2000] [--rounds 5]
                                 [--http-repeats 1000]

Compute is `assess(scene)` on an already-validated scene: reading the agents' numbers from
their models (`services.rule_aeb.agents.pack_agents`), rollout, triggers, decision, prompt.
One more column times parsing the scene's JSON with `Scene.model_validate_json` and
assessing it: the whole work of a request but HTTP. The round trip is a
keep-alive `http.client` connection POSTing the scene's JSON to a live `dual-aeb serve rule`
process on 127.0.0.1, one request at a time: parsing, validation, compute and serialisation
included. Scenes: `bench.scenes.road_scene` (15 steps of 0.2 s),
half of the agents with a 6-point prediction; one column repeats compute with none. The
compute cases alternate in rounds; a p50 is the median of the rounds' p50s.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import gc
import http.client
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from bench.live import serve
from bench.machine import machine
from bench.scenes import road_scene
from proto import Scene
from services.rule_aeb import assess


def percentiles(samples: list[float]) -> tuple[float, float]:
    arr = np.asarray(samples) * 1e3
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def _samples(work: Callable[[], object], repeats: int) -> list[float]:
    samples = []
    gc.disable()
    try:
        for _ in range(repeats):
            start = time.perf_counter()
            work()
            samples.append(time.perf_counter() - start)
    finally:
        gc.enable()
    return samples


@dataclass(frozen=True)
class ComputeTiming:
    p50: float  # [ms] median over the rounds of each round's p50
    p50_range: tuple[float, float]  # [ms] the rounds' lowest and highest p50
    p99: float  # [ms] over all samples


def time_compute_rounds(n_agents: int, repeats: int, rounds: int = 5
                        ) -> dict[str, ComputeTiming]:
    """Compute timings of `assess` with predictions ("predictions") and without ("none"),
    and of parsing the scene with predictions and assessing it ("parse"), measured in
    `rounds` rounds that alternate the cases, so that all see the same moments of this
    shared VM and one burst of noise moves one round, not the result."""
    scenes = {p: road_scene(n_agents, predictions=p) for p in (True, False)}
    body = scenes[True].model_dump_json(exclude_none=True).encode()
    cases: dict[str, Callable[[], object]] = {
        "predictions": functools.partial(assess, scenes[True]),
        "none": functools.partial(assess, scenes[False]),
        "parse": lambda: assess(Scene.model_validate_json(body)),
    }
    for work in cases.values():
        for _ in range(50):
            work()
    pooled: dict[str, list[float]] = {case: [] for case in cases}
    medians: dict[str, list[float]] = {case: [] for case in cases}
    for _ in range(rounds):
        for case, work in cases.items():
            samples = _samples(work, max(1, repeats // rounds))
            pooled[case] += samples
            medians[case].append(float(np.median(samples)) * 1e3)
    return {case: ComputeTiming(float(np.median(medians[case])),
                                (min(medians[case]), max(medians[case])),
                                percentiles(pooled[case])[1]) for case in cases}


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
    parser.add_argument("--repeats", type=int, default=2000, help="per scene, over all rounds")
    parser.add_argument("--rounds", type=int, default=5,
                        help="rounds alternating the compute cases")
    parser.add_argument("--http-repeats", type=int, default=1000)
    parser.add_argument("--url", default=None, help="a running rule service (default: start one)")
    args = parser.parse_args(argv)

    rows = []
    with contextlib.nullcontext(args.url) if args.url else serve("rule") as url:
        for n in args.agents:
            compute = time_compute_rounds(n, args.repeats, args.rounds)
            h50, h99 = time_http(url, n, args.http_repeats)
            rows.append((n, compute, h50, h99))
    print(f"Rule AEB latency; {machine()}; load average {os.getloadavg()[0]:.1f}; 15 steps of "
          f"0.2 s; road_scene(seed 0); compute p50: median over {args.rounds} rounds [range]")
    print()
    print("| agents | compute p50 (ms) | compute p99 (ms) | compute p50, no predictions (ms) "
          "| parse + compute p50 (ms) | HTTP p50 (ms) | HTTP p99 (ms) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")

    def p50(timing: ComputeTiming) -> str:
        return f"{timing.p50:.3f} [{timing.p50_range[0]:.3f}, {timing.p50_range[1]:.3f}]"

    for n, compute, h50, h99 in rows:
        print(f"| {n} | {p50(compute['predictions'])} | {compute['predictions'].p99:.3f} "
              f"| {p50(compute['none'])} | {p50(compute['parse'])} | {h50:.3f} | {h99:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
