"""A test double of the gateway's MLLM upstream, for its tests and its benchmark (the rule
service itself serves as the real upstream).

    python -m gateway.fakes mllm --port 9102 --behaviour slow --delay-s 1.0

The fake MLLM answers `POST /v1/infer` by its behaviour: `healthy` (after `delay_s`),
`slow` (the same, meant with a delay past the budget), `hang` (never answers: the fault
injected), `error` (500) or `unavailable` (503). `POST /fake/config` changes the behaviour,
the action and the probability live; `GET /fake/stats` counts the calls per stream.
"""

from __future__ import annotations

import argparse
import asyncio
from collections import Counter
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CollectorRegistry

from proto import Action, Answers, InferRequest, InferResponse, InferTimings, Limits
from services.common import install_common, parse_body
from services.common.metrics import add_process_metrics

__all__ = ["fake_mllm_app"]

BEHAVIOURS = ("healthy", "slow", "hang", "error", "unavailable")


def fake_mllm_app(*, behaviour: str = "healthy", delay_s: float = 0.0,
                  action: str = "normal", brake_probability: float = 0.1) -> FastAPI:
    config: dict[str, Any] = {"behaviour": behaviour, "delay_s": delay_s, "action": action,
                              "brake_probability": brake_probability}
    calls: Counter[str] = Counter()
    app = FastAPI(title="fake MLLM")
    install_common(app, registry=add_process_metrics(CollectorRegistry()), ready=lambda: True)

    @app.post("/v1/infer")
    async def infer(request: Request) -> Response:
        body = await parse_body(request, InferRequest, Limits(), 50_000_000)
        calls[body.stream_id] += 1
        calls["_frames_last"] = len(body.frames)
        mode = config["behaviour"]
        if mode == "hang":
            await asyncio.sleep(3600)
        if mode == "error":
            return JSONResponse({"detail": "fake failure"}, status_code=500)
        if mode == "unavailable":
            return JSONResponse({"detail": "fake queue full"}, status_code=503)
        if config["delay_s"] > 0:
            await asyncio.sleep(config["delay_s"])
        act = Action(config["action"])
        answer = InferResponse(
            action=act, brake_probability=config["brake_probability"],
            answers=Answers(decision=f"{act.value.replace('_', ' ').capitalize()}. (fake)"),
            model="fake-mllm", batch_size=1,
            timings_ms=InferTimings(queue=0.0, compute=config["delay_s"] * 1e3))
        return Response(answer.model_dump_json(), media_type="application/json")

    @app.post("/fake/config")
    async def set_config(request: Request) -> dict[str, Any]:
        update = await request.json()
        unknown = set(update) - set(config)
        if unknown or update.get("behaviour", "healthy") not in BEHAVIOURS:
            return {"error": f"unknown keys {sorted(unknown)} or behaviour"}
        config.update(update)
        return config

    @app.get("/fake/stats")
    async def stats() -> dict[str, Any]:
        per_stream = {k: v for k, v in calls.items() if not k.startswith("_")}
        return {"calls": sum(per_stream.values()), "by_stream": per_stream,
                "frames_last": calls.get("_frames_last", 0)}

    return app


def main(argv: list[str] | None = None) -> int:
    import uvicorn

    parser = argparse.ArgumentParser(prog="python -m gateway.fakes", description=__doc__)
    parser.add_argument("kind", choices=("mllm",))
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--behaviour", choices=BEHAVIOURS, default="healthy")
    parser.add_argument("--delay-s", type=float, default=0.0)
    parser.add_argument("--action", choices=[a.value for a in Action], default="normal")
    parser.add_argument("--brake-probability", type=float, default=0.1)
    args = parser.parse_args(argv)
    app = fake_mllm_app(behaviour=args.behaviour, delay_s=args.delay_s, action=args.action,
                        brake_probability=args.brake_probability)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning", access_log=False,
                timeout_graceful_shutdown=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
