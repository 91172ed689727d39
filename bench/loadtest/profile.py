"""A latency profile in front of the MLLM service: a proxy that answers each inference no
earlier than a device of the paper's table would.

    python -m bench.loadtest.profile --upstream http://127.0.0.1:8102 --profile orin-trt \
        --port 8103

Every `POST /v1/infer` goes to the real service at once; its answer is held until the
profile's latency has passed since the proxy received the request (the answer leaves at
max(real, profile)): the decision-only latency S for `decision` and `signal` requests, the
full latency F for `full` ones (Dual-AEB paper, latency table). A request whose
`deadline_ms` is shorter than that gets 504 at its deadline, as the service itself answers
a deadline it cannot meet. Answers keep the service's verdict; their `model` gains
` [profile <name>]` and they carry the header `X-Latency-Profile`. `/healthz`, `/readyz`
and `/metrics` pass through; `/metrics` adds `dual_aeb_profile_info{profile=...}` and
`dual_aeb_profile_requests_total{outcome}`.

What it models: the latency of one call on that device, nothing of its throughput (calls
are held independently, as if the device batched any number at no extra cost). It is a
profile on this machine, never a measurement of the device; reports say so.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

__all__ = ["PROFILES", "Profile", "profile_app"]

HEADER = "X-Latency-Profile"


@dataclass(frozen=True)
class Profile:
    name: str
    device: str  # what the paper measured
    decision_s: float  # [s] the paper's S: decision only
    full_s: float  # [s] the paper's F: all three rounds

    def latency_s(self, mode: str) -> float:
        return self.full_s if mode == "full" else self.decision_s

    def label(self) -> str:
        return (f"latency profile {self.name} ({self.device}: S {self.decision_s:g} s, "
                f"F {self.full_s:g} s, from the paper's table; a delay proxy in front of the "
                f"MLLM service, not a measurement of that device)")


PROFILES: dict[str, Profile] = {p.name: p for p in (
    Profile("orin", "Jetson Orin", 3.87, 11.44),
    Profile("orin-trt", "Jetson Orin + TensorRT", 1.21, 4.86),
    Profile("a100", "A100", 0.68, 1.55),
    Profile("a100-trt", "A100 + TensorRT", 0.31, 0.96),
)}


def profile_app(upstream: str, profile: Profile, *, transport=None):
    """The proxy as an ASGI app. `transport`: an httpx transport for the upstream (tests)."""
    import httpx
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse, Response
    from prometheus_client import CollectorRegistry, Counter, Gauge, generate_latest

    registry = CollectorRegistry()
    info = Gauge("dual_aeb_profile_info", "the latency profile this proxy holds answers to "
                 "(a profile, not a device measurement)",
                 ["profile", "device", "decision_s", "full_s"], registry=registry)
    info.labels(profile.name, profile.device, f"{profile.decision_s:g}",
                f"{profile.full_s:g}").set(1)
    outcomes = Counter("dual_aeb_profile_requests", "inference requests by outcome (ok, "
                       "deadline, upstream_status, upstream_error)", ["outcome"],
                       registry=registry)
    client = httpx.AsyncClient(base_url=upstream.rstrip("/"), transport=transport,
                               timeout=httpx.Timeout(600.0, connect=5.0),
                               limits=httpx.Limits(max_connections=256,
                                                   max_keepalive_connections=64))

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        try:
            yield
        finally:
            await client.aclose()

    app = FastAPI(title=f"latency profile {profile.name}", lifespan=lifespan)
    app.state.upstream = client
    stamp = {HEADER: profile.name}

    async def infer(request: Request) -> Response:
        received = time.monotonic()
        body = await request.body()
        try:
            parsed = json.loads(body)
            mode = str(parsed.get("mode") or "decision")
            deadline_ms = parsed.get("deadline_ms")
        except (ValueError, AttributeError):
            mode, deadline_ms = "decision", None
        try:
            answer = await client.post("/v1/infer", content=body,
                                       headers={"content-type": "application/json"})
        except httpx.HTTPError as exc:
            outcomes.labels("upstream_error").inc()
            return JSONResponse({"detail": f"upstream: {type(exc).__name__}"}, 502,
                                headers=stamp)
        if answer.status_code != 200:  # refused or failed: as fast as the service said so
            outcomes.labels("upstream_status").inc()
            return Response(answer.content, answer.status_code, headers=stamp,
                            media_type=answer.headers.get("content-type"))
        hold_s = profile.latency_s(mode)
        if isinstance(deadline_ms, int | float) and hold_s * 1e3 > deadline_ms:
            await asyncio.sleep(max(0.0, received + deadline_ms / 1e3 - time.monotonic()))
            outcomes.labels("deadline").inc()
            return JSONResponse({"detail": f"deadline_ms {deadline_ms:g} passed: the "
                                 f"{profile.name} profile answers {mode} in {hold_s:g} s"},
                                504, headers=stamp)
        await asyncio.sleep(max(0.0, received + hold_s - time.monotonic()))
        verdict = answer.json()
        verdict["model"] = f"{verdict.get('model', '')} [profile {profile.name}]"
        outcomes.labels("ok").inc()
        return JSONResponse(verdict, headers=stamp)

    async def passthrough(path: str) -> Response:
        try:
            answer = await client.get(path, timeout=5.0)
        except httpx.HTTPError as exc:
            return JSONResponse({"detail": f"upstream: {type(exc).__name__}"}, 502,
                                headers=stamp)
        content = answer.content
        if path == "/metrics" and answer.status_code == 200:
            content = content + generate_latest(registry)
        return Response(content, answer.status_code, headers=stamp,
                        media_type=answer.headers.get("content-type"))

    app.router.add_route("/v1/infer", infer, methods=["POST"])

    def route(path: str):
        async def endpoint() -> Response:
            return await passthrough(path)
        return endpoint

    for path in ("/healthz", "/readyz", "/metrics"):
        app.add_api_route(path, route(path), methods=["GET"])
    return app


def main(argv: list[str] | None = None) -> int:
    import uvicorn

    parser = argparse.ArgumentParser(prog="python -m bench.loadtest.profile",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--upstream", required=True, help="the MLLM service's base URL")
    parser.add_argument("--profile", required=True, choices=sorted(PROFILES))
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args(argv)
    uvicorn.run(profile_app(args.upstream, PROFILES[args.profile]), host=args.host,
                port=args.port, log_level="warning", access_log=False,
                timeout_graceful_shutdown=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
