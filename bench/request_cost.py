"""What one decision costs each process, in CPU instructions (callgrind), by stage.

    python -m bench.request_cost [--steps 20] [--rounds 3] [--valgrind valgrind]

The load test's requests (`bench.loadtest.scenes`: a hazard and a clear layout, `--steps`
scene steps spread over each one's cycle, 96 px frames) go through each stage below in a
process of their own under callgrind, once with only the first request and once with all of
them `--rounds` times: the difference over the requests added is a stage's instructions per
request. With string hashing fixed (`PYTHONHASHSEED=0`) and the garbage collector off while
they run, that is the same on any run of the same code and libraries; clock time on a
shared VM varies two- to threefold from hour to hour.

- `gateway parse`: `DecideRequest` from the body (`validate_body`: pydantic's validation
  and the duplicate-key check), as the gateway's fast path reads it;
- `duplicate-key check`: that check alone (a second parse, by the standard library);
- `rule parse`: the `Scene` alone, as the gateway serialises it for the rule service;
- `rule core`: `assess` of the validated scene;
- `gateway app`: the gateway's ASGI app in process, body in, answer out (parse, streams,
  arbitration, the decision log, metrics), the rule service answering at once with a fixed
  decision (its core not counted), no MLLM;
- `rule app`: the rule service's ASGI app in process (parse, core, answer, metrics).

User space only: the HTTP server's work outside the app (uvicorn reading and writing
sockets) and the kernel's are not counted. Needs valgrind.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from bench.machine import machine

__all__ = ["STAGES", "main"]

STAGES = ("gateway parse", "duplicate-key check", "rule parse", "rule core", "gateway app",
          "rule app")
KINDS = ("hazard", "clear")
_COLLECTED = re.compile(r"Collected : (\d+)")


def _bodies(kind: str, steps: int) -> list[bytes]:
    """`steps` request bodies of one layout kind, spread over its cycle."""
    from bench.loadtest.client import request_head
    from bench.loadtest.scenes import CYCLE_S, Layout, build_scenery

    layout = Layout(kind, 0)
    scenery = build_scenery([layout], frame_size=96, frame_hz=2)
    return [request_head("cost", 1.0 + k * CYCLE_S / steps, 50.0)
            + scenery.tail(layout, k * CYCLE_S / steps) for k in range(steps)]


def _asgi_post(app: Callable, path: str) -> Callable[[bytes], None]:
    """A synchronous POST of one body through `app` (one event loop, kept open)."""
    loop = asyncio.new_event_loop()

    def post(body: bytes) -> None:
        sent: list[dict] = []

        async def receive() -> dict:
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(message: dict) -> None:
            sent.append(message)

        scope = {"type": "http", "method": "POST", "path": path, "raw_path": path.encode(),
                 "headers": [(b"content-type", b"application/json"), (b"host", b"127.0.0.1"),
                             (b"content-length", str(len(body)).encode())],
                 "query_string": b"", "http_version": "1.1", "scheme": "http",
                 "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "state": {}}
        loop.run_until_complete(app(scope, receive, send))
        if sent[0]["status"] != 200:
            raise RuntimeError(f"{path} answered {sent[0]['status']}: {sent[1:]}")

    post.loop = loop  # type: ignore[attr-defined]
    return post


def _stage(stage: str, bodies: list[bytes], tmp: str) -> Callable[[bytes], object]:
    """The work of `stage` on one request body."""
    from proto import DecideRequest, Limits, Scene
    from services.common.http import reject_duplicate_keys, validate_body

    limits = Limits()

    def scene_json(body: bytes) -> bytes:  # as the gateway sends it to the rule service
        return DecideRequest.model_validate_json(body).scene.model_dump_json().encode()

    if stage == "gateway parse":
        return lambda body: validate_body(body, DecideRequest, limits)
    if stage == "duplicate-key check":
        return lambda body: reject_duplicate_keys(body, "DecideRequest")
    if stage == "rule parse":
        scenes = {body: scene_json(body) for body in bodies}
        return lambda body: validate_body(scenes[body], Scene, limits)
    if stage == "rule core":
        from services.rule_aeb.decide import assess

        parsed = {body: Scene.model_validate_json(scene_json(body)) for body in bodies}
        return lambda body: assess(parsed[body])
    if stage == "rule app":
        from services.rule_aeb.app import create_app

        post = _asgi_post(create_app(), "/v1/assess")
        scenes = {body: scene_json(body) for body in bodies}
        return lambda body: post(scenes[body])
    if stage == "gateway app":
        return _gateway_app(bodies, tmp)
    raise ValueError(f"unknown stage {stage!r}")


def _gateway_app(bodies: list[bytes], tmp: str) -> Callable[[bytes], object]:
    from gateway.app import create_app
    from gateway.config import GatewaySettings
    from proto import Scene
    from services.rule_aeb.decide import assess

    fixed = assess(Scene.model_validate(json.loads(bodies[0])["scene"]))

    class FixedRule:  # the rule service, answering at once
        async def assess(self, scene, *, scene_json=None, timeout_s=None, on_sent=None):
            if on_sent is not None:
                on_sent()
            return fixed

        async def aclose(self) -> None:
            pass

    app = create_app(GatewaySettings(mllm_urls=[], log_path=f"{tmp}/decisions.jsonl"),
                     rule=FixedRule())
    post = _asgi_post(app, "/v1/decide")
    lifespan = app.router.lifespan_context(app)
    post.loop.run_until_complete(lifespan.__aenter__())  # type: ignore[attr-defined]
    post.lifespan = lifespan  # type: ignore[attr-defined]  # (held: its exit stops the service)
    return post


def _worker(stage: str, bodies_path: str, rounds: int) -> None:
    import gc

    bodies = [body.encode() for body in json.loads(Path(bodies_path).read_text())]
    with tempfile.TemporaryDirectory() as tmp:
        work = _stage(stage, bodies, tmp)
        work(bodies[0])  # first calls fill caches: not counted
        gc.collect()
        gc.disable()  # a collection would land in one run and not the other
        for body in (bodies * rounds)[1:]:
            work(body)


def _instructions(valgrind: str, stage: str, bodies_path: Path, rounds: int) -> int:
    done = subprocess.run(
        [valgrind, "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable,
         "-m", "bench.request_cost", "--worker", stage, str(bodies_path), str(rounds)],
        capture_output=True, text=True, env={**os.environ, "PYTHONHASHSEED": "0"})
    found = _COLLECTED.search(done.stderr)
    if done.returncode != 0 or found is None:
        raise RuntimeError(f"{stage} ({bodies_path.name}) under callgrind failed:\n"
                           f"{done.stderr[-2000:]}")
    return int(found.group(1))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20,
                        help="scenes per layout kind, spread over its cycle")
    parser.add_argument("--rounds", type=int, default=3, help="passes over the requests")
    parser.add_argument("--valgrind", default="valgrind")
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        stage, bodies_path, rounds = args.worker
        _worker(stage, bodies_path, int(rounds))
        return 0
    if args.steps < 1 or args.rounds < 1 or args.steps * args.rounds < 2:
        parser.error("--steps and --rounds must be positive, with at least two requests")
    if shutil.which(args.valgrind) is None:
        parser.error(f"{args.valgrind!r} not found: this benchmark counts instructions "
                     "with callgrind (Debian: apt install valgrind)")
    print(f"Instructions per request (callgrind, user space), {machine()}; "
          f"{args.steps} scenes per layout kind, {args.rounds} rounds\n")
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for kind in KINDS:  # built here: rendering frames under callgrind takes minutes
            paths[kind] = Path(tmp) / f"{kind}.json"
            paths[kind].write_text(json.dumps([b.decode() for b in _bodies(kind, args.steps)]))
        print("| stage | " + " | ".join(f"{kind} (M)" for kind in KINDS) + " |")
        print("|---|" + "---:|" * len(KINDS))
        for stage in STAGES:
            cells = []
            for kind in KINDS:
                base = _instructions(args.valgrind, stage, paths[kind], rounds=0)
                full = _instructions(args.valgrind, stage, paths[kind], args.rounds)
                cells.append(f"{(full - base) / (args.steps * args.rounds - 1) / 1e6:.2f}")
            print(f"| {stage} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
