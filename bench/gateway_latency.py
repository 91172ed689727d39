"""What the gateway adds over a direct rule call, with the MLLM healthy, slow and dead.

    python -m bench.gateway_latency [--requests 1000] [--rounds 5] [--budget-ms 50] [--out r.json]

Starts the rule service (`dual-aeb serve rule`), fake MLLMs (`gateway.fakes`: healthy
answering in `--healthy-ms`, slow answering in `--slow-ms`, beyond the budget) and one
gateway per MLLM case, all on 127.0.0.1. Each case sends `--requests` back-to-back requests
from one keep-alive client, alternating a direct `POST /v1/assess` with the same scene and a
`POST /v1/decide` through the gateway, so both see the same machine state. The requests'
timestamps follow the real clock, so the MLLM is asked every `mllm_interval_s` (2.5 s) while
the rules say normal (scene `clear`), and on every request while they brake (scene
`hazard`, a stopped car 15 m ahead at 10 m/s), one call in flight at a time.

Why rounds: on a small shared machine the cost of a hop swings with whatever else runs
(up to 2x between runs), and a case measured in one block would carry the load of its
moment. So each case's requests are split into `--rounds` rounds, the cases take turns
round by round in a new random order each time (a new stream each), and "added p50" is
the median over the rounds of (gateway p50 - rule p50) within the round, with its range.
The other columns pool all rounds. The machine and its load average are printed with it.

Latencies are measured from send to answer by the client (closed loop: one request at a
time, so there is no queueing and no coordinated omission to correct for).
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import platform
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from bench.machine import cpu_model

REPO = Path(__file__).resolve().parents[1]
PLAN = [{"t": 0.5 * i, "x": 5.0 * i, "y": 0.0} for i in range(1, 7)]
SCENES = {
    "clear": {"ego": {"speed": 10.0}, "agents": [], "plan": PLAN},
    "hazard": {"ego": {"speed": 10.0}, "plan": PLAN, "agents": [
        {"id": "veh-7", "category": "vehicle", "x": 15.0, "y": 0.0, "heading": 0.0,
         "length": 4.5, "width": 1.8, "attributes": {"color": "black"}}]},
}



def noise_png(n_bytes: int) -> str:
    """A whole base64 PNG of random pixels, about `n_bytes` long before base64."""
    import io

    from PIL import Image

    side = max(1, int((n_bytes / 3) ** 0.5))
    buf = io.BytesIO()
    Image.frombytes("RGB", (side, side), random.randbytes(3 * side * side)).save(buf, "PNG")
    return base64.b64encode(buf.getvalue()).decode()

def free_ports(n: int) -> list[int]:
    """`n` distinct free ports: each bound until all are chosen. (One at a time, a port just
    chosen is free again until its process binds it, and could be handed out twice: then the
    second process fails to start and its URL reaches the first, e.g. the slow fake MLLM's
    URL the healthy one.)"""
    socks = []
    try:
        for _ in range(n):
            sock = socket.socket()
            socks.append(sock)
            sock.bind(("127.0.0.1", 0))
        return [sock.getsockname()[1] for sock in socks]
    finally:
        for sock in socks:
            sock.close()


def start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_ready(url: str, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(url + "/readyz", timeout=1.0).status_code == 200:
                return
        time.sleep(0.05)
    raise TimeoutError(f"{url} not ready")


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def run_round(client: httpx.Client, rule: str, gateway: str, scene_name: str, n: int,
              budget_ms: float, frame: str) -> dict:
    """One round of one case: `n` pairs (direct, through the gateway) after 20 warm-up pairs."""
    scene = json.dumps(SCENES[scene_name]).encode()
    stream = f"bench-{scene_name}-{random.randrange(1 << 30)}"
    # bodies pre-encoded, so the client's JSON work does not count against either path
    head = b'{"stream_id": "' + stream.encode() + b'", "timestamp": '
    tail = b', "scene": ' + scene + b', "frame": "' + frame.encode() + b'", "budget_ms": ' \
        + repr(budget_ms).encode() + b"}"
    headers = {"content-type": "application/json"}
    direct, via, sources, fallbacks = [], [], {}, {}
    start = time.perf_counter()
    for i in range(-20, n):  # 20 warm-up rounds, not counted
        t = time.perf_counter()
        response = client.post(rule + "/v1/assess", content=scene, headers=headers)
        d = (time.perf_counter() - t) * 1e3
        assert response.status_code == 200, response.text
        body = head + repr(time.perf_counter() - start).encode() + tail  # stream clock = real
        t = time.perf_counter()
        response = client.post(gateway + "/v1/decide", content=body, headers=headers)
        g = (time.perf_counter() - t) * 1e3
        assert response.status_code == 200, response.text
        if i < 0:
            continue
        out = response.json()
        direct.append(d)
        via.append(g)
        sources[out["source"]] = sources.get(out["source"], 0) + 1
        reason = out["fallback_reason"] or "none"
        fallbacks[reason] = fallbacks.get(reason, 0) + 1
    return {"direct": direct, "via": via, "sources": sources, "fallbacks": fallbacks}


def summarise(rounds: list[dict], budget_ms: float) -> dict:
    """Pooled percentiles, and the added p50 as the median (and range) over the rounds."""
    direct = [v for r in rounds for v in r["direct"]]
    via = [v for r in rounds for v in r["via"]]
    added = [pct(r["via"], 0.5) - pct(r["direct"], 0.5) for r in rounds]
    sources: dict[str, int] = {}
    fallbacks: dict[str, int] = {}
    for r in rounds:
        for into, counts in ((sources, r["sources"]), (fallbacks, r["fallbacks"])):
            for key, count in counts.items():
                into[key] = into.get(key, 0) + count
    return {
        "direct_p50": pct(direct, 0.5), "direct_p99": pct(direct, 0.99),
        "gateway_p50": pct(via, 0.5), "gateway_p99": pct(via, 0.99), "gateway_max": max(via),
        "added_p50": statistics.median(added), "added_p50_min": min(added),
        "added_p50_max": max(added), "added_p50_rounds": added,
        "over_budget": sum(v > budget_ms for v in via), "sources": sources,
        "fallbacks": fallbacks,
    }


def over_budget_counter(client: httpx.Client, gateway: str) -> float:
    for line in client.get(gateway + "/metrics").text.splitlines():
        if line.startswith("dual_aeb_gateway_over_budget_total "):
            return float(line.split()[1])
    raise RuntimeError("no over_budget counter")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=1000, help="per case, all rounds")
    parser.add_argument("--rounds", type=int, default=5,
                        help="rounds per case, the cases taking turns (see above)")
    parser.add_argument("--budget-ms", type=float, default=50.0)
    parser.add_argument("--healthy-ms", type=float, default=10.0,
                        help="the healthy fake MLLM's answer time")
    parser.add_argument("--slow-ms", type=float, default=300.0,
                        help="the slow fake MLLM's answer time (beyond the budget)")
    parser.add_argument("--frame-bytes", type=int, default=30_000,
                        help="about the size of the (noise) PNG frame sent with each request")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)

    frame = noise_png(args.frame_bytes)
    procs: list[subprocess.Popen] = []
    tmp = Path(tempfile.mkdtemp(prefix="gw-bench-"))
    try:
        rule_port, dead_port, *ports = free_ports(7)  # rule, dead MLLM, 2 fakes, 3 gateways
        procs.append(start(["cli.main", "serve", "rule", "--host", "127.0.0.1",
                            "--port", str(rule_port)]))
        rule = f"http://127.0.0.1:{rule_port}"
        mllms = {"healthy": ("healthy", args.healthy_ms), "slow": ("slow", args.slow_ms)}
        mllm_urls = {"dead": f"http://127.0.0.1:{dead_port}"}
        for name, (behaviour, delay_ms) in mllms.items():
            port = ports.pop()
            procs.append(start(["gateway.fakes", "mllm", "--port", str(port), "--behaviour",
                                behaviour, "--delay-s", str(delay_ms / 1e3), "--action",
                                "early_warning", "--brake-probability", "0.3"]))
            mllm_urls[name] = f"http://127.0.0.1:{port}"
        gateways = {}
        for name in ("healthy", "slow", "dead"):
            port = ports.pop()
            procs.append(start(["cli.main", "serve", "gateway", "--host", "127.0.0.1",
                                "--port", str(port), "--rule-url", rule, "--mllm-url",
                                mllm_urls[name], "--log-path", str(tmp / f"{name}.jsonl")]))
            gateways[name] = f"http://127.0.0.1:{port}"
        for url in [rule, *mllm_urls.values(), *gateways.values()]:
            if url != mllm_urls["dead"]:
                wait_ready(url)

        cases = [(mllm, scene) for mllm in ("healthy", "slow", "dead")
                 for scene in ("clear", "hazard")]
        per_round = max(1, args.requests // args.rounds)
        rounds: dict[str, list[dict]] = {f"{m}/{s}": [] for m, s in cases}
        load_before = os.getloadavg()
        with httpx.Client(timeout=10) as client:
            for _ in range(args.rounds):
                for mllm, scene in random.sample(cases, len(cases)):
                    rounds[f"{mllm}/{scene}"].append(run_round(
                        client, rule, gateways[mllm], scene, per_round, args.budget_ms, frame))
            counted = {mllm: over_budget_counter(client, gateways[mllm])
                       for mllm in ("healthy", "slow", "dead")}
        load_after = os.getloadavg()
        results = {case: summarise(rs, args.budget_ms) for case, rs in rounds.items()}
    finally:
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()

    machine = (f"{cpu_model()}, {platform.machine()}, {os.cpu_count()} cores, "
               f"Python {platform.python_version()}, load average {load_before[0]:.1f} before, "
               f"{load_after[0]:.1f} after")
    print(f"machine: {machine}")
    print(f"{per_round * args.rounds} requests per case in {args.rounds} rounds, budget "
          f"{args.budget_ms} ms, frame {args.frame_bytes} B, healthy MLLM {args.healthy_ms} ms,"
          f" slow {args.slow_ms} ms; added p50: median over the rounds [min, max]")
    print("| MLLM / scene | rule p50 | rule p99 | gateway p50 | gateway p99 | gateway max "
          "| added p50 | over budget | sources | fallbacks |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for case, r in results.items():
        print(f"| {case} | {r['direct_p50']:.2f} | {r['direct_p99']:.2f} | "
              f"{r['gateway_p50']:.2f} | {r['gateway_p99']:.2f} | {r['gateway_max']:.2f} | "
              f"{r['added_p50']:+.2f} [{r['added_p50_min']:+.2f}, {r['added_p50_max']:+.2f}] | "
              f"{r['over_budget']} | {r['sources']} | {r['fallbacks']} |")
    print("gateway's own over_budget counter (both scenes, warm-up included): "
          + ", ".join(f"{k} {v:g}" for k, v in counted.items()))
    if args.out:
        args.out.write_text(json.dumps({"machine": machine, "args": {
            k: str(v) for k, v in vars(args).items()}, "results": results,
            "gateway_over_budget": counted}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
