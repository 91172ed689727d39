"""Shared pieces of the gateway tests: scenes, decisions, fake clients, live processes."""

from __future__ import annotations

import asyncio
import base64
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from bench.live import free_port, live, wait_ready  # noqa: F401  (one copy, shared)
from gateway.clients import (
    UpstreamBusy,
    UpstreamFailed,
    UpstreamRejected,
    UpstreamTimeout,
    UpstreamUnavailable,
)
from proto import (
    Action,
    Answers,
    InferRequest,
    InferResponse,
    InferTimings,
    Reason,
    RuleDecision,
    Scene,
)

REPO = Path(__file__).resolve().parents[2]


def png_frame(side: int = 8, *, seed: int = 0) -> str:
    """A whole base64 PNG of `side` x `side` noise (about 3 * side**2 bytes)."""
    import io
    import random

    from PIL import Image

    buf = io.BytesIO()
    Image.frombytes("RGB", (side, side), random.Random(seed).randbytes(3 * side * side)).save(
        buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


FRAME = png_frame()  # a frame as the gateway checks it: a whole PNG
PLAN = [{"t": 0.5 * i, "x": 5.0 * i, "y": 0.0} for i in range(1, 7)]  # 10 m/s straight ahead


def scene(ahead_m: float | None = None) -> Scene:
    """The ego at 10 m/s; a stopped black car `ahead_m` metres ahead, or an empty road."""
    agents = [] if ahead_m is None else [
        {"id": "veh-7", "category": "vehicle", "x": ahead_m, "y": 0.0, "heading": 0.0,
         "length": 4.5, "width": 1.8, "attributes": {"color": "black"}}]
    return Scene.model_validate({"ego": {"speed": 10.0}, "agents": agents, "plan": PLAN})


def decide_body(stream: str, timestamp: float, *, ahead_m: float | None = None,
                frame: str | None = FRAME, budget_ms: float | None = 50.0) -> dict:
    body: dict = {"stream_id": stream, "timestamp": timestamp,
                  "scene": scene(ahead_m).model_dump(mode="json", exclude_none=True)}
    if frame is not None:
        body["frame"] = frame
    if budget_ms is not None:
        body["budget_ms"] = budget_ms
    return body


def rule_decision(action: str, ttc: float | None = None) -> RuleDecision:
    fired = {"normal": "none", "early_warning": "warning_ttc", "emergency_braking": "collision"}
    return RuleDecision(
        action=Action(action), brake=action == "emergency_braking", time_to_collision=ttc,
        trigger_times=[] if ttc is None else [ttc], critical_agent_id=None if ttc is None
        else "veh-7", aeb_prompt=f"Initial decision: {action}.", compute_ms=0.1,
        reason=Reason(rule=fired[action], infraction_time=ttc), policy="graded")


def infer_response(action: str, p: float = 0.5) -> InferResponse:
    return InferResponse(action=Action(action), brake_probability=p,
                         answers=Answers(decision=action), model="fake", batch_size=1,
                         timings_ms=InferTimings(queue=0.0, compute=1.0))


class FakeRule:
    """A RuleClient: a fixed decision, or a failure / delay."""

    def __init__(self, decision: RuleDecision | None = None, *, fail: bool = False,
                 delay_s: float = 0.0) -> None:
        self.decision = decision or rule_decision("normal")
        self.fail, self.delay_s, self.calls = fail, delay_s, 0

    async def assess(self, scene: Scene, *, scene_json: bytes | None = None,
                     timeout_s: float,
                     on_sent: Callable[[], object] | None = None) -> RuleDecision:
        self.calls += 1
        if self.delay_s:
            try:
                async with asyncio.timeout(timeout_s):  # a RuleClient keeps its own timeout
                    await asyncio.sleep(self.delay_s)
            except TimeoutError as exc:
                raise UpstreamTimeout("fake rule late") from exc
        if self.fail:
            raise UpstreamUnavailable("fake rule down")
        return self.decision

    async def aclose(self) -> None:
        return None


class FakeMllm:
    """An MllmClient: answers `action` after `delay_s`, or fails; records the requests."""

    base_url = None  # in process

    def __init__(self, action: str = "normal", *, p: float = 0.2, delay_s: float = 0.0,
                 fail: str | None = None) -> None:
        self.action, self.p, self.delay_s, self.fail = action, p, delay_s, fail
        self.requests: list[InferRequest] = []
        self.concurrent = self.max_concurrent = 0

    async def infer(self, request: InferRequest, *, timeout_s: float) -> InferResponse:
        self.requests.append(request)
        self.concurrent += 1
        self.max_concurrent = max(self.max_concurrent, self.concurrent)
        try:
            if self.delay_s:
                await asyncio.sleep(self.delay_s)
            if self.fail == "unavailable":
                raise UpstreamUnavailable("fake MLLM down")
            if self.fail == "busy":
                raise UpstreamBusy("fake MLLM: 503 (busy) queue full")
            if self.fail == "timeout":
                raise UpstreamTimeout("fake MLLM late")
            if self.fail == "rejected":
                raise UpstreamRejected("fake MLLM: 422 frames[0] undecodable")
            if self.fail == "error":
                raise UpstreamFailed("fake MLLM: 500 model failure")
            return infer_response(self.action, self.p)
        finally:
            self.concurrent -= 1

    async def warm_up(self) -> None:  # nothing to open
        pass

    async def aclose(self) -> None:
        return None


def rule_server_args(port: int) -> list[str]:
    """The real rule service."""
    return ["cli.main", "serve", "rule", "--host", "127.0.0.1", "--port", str(port)]


def fake_mllm_args(port: int, behaviour: str = "healthy", *, delay_s: float = 0.0,
                   action: str = "normal", p: float = 0.1) -> list[str]:
    return ["gateway.fakes", "mllm", "--port", str(port), "--behaviour", behaviour,
            "--delay-s", str(delay_s), "--action", action, "--brake-probability", str(p)]


def gateway_args(port: int, rule_url: str, mllm_url: str, log: Path, *extra: str) -> list[str]:
    return ["cli.main", "serve", "gateway", "--host", "127.0.0.1", "--port", str(port),
            "--rule-url", rule_url, "--mllm-url", mllm_url, "--log-path", str(log), *extra]


# Timing on a shared 2-core machine: "within budget plus a few ms" for nearly every answer,
# and no answer anywhere near what waiting for the MLLM would cost (its deadline is 4 s).
SLACK_MS = 5.0
STALL_MS = 60.0  # an oversubscribed OS may stall a process this long, rarely
MOSTLY = 0.9


def assert_in_budget(samples: list[tuple[float, float]], slack_ms: float = SLACK_MS) -> None:
    """(elapsed, budget) pairs: all within budget + STALL_MS, MOSTLY within budget + slack."""
    late = sorted(elapsed - budget for elapsed, budget in samples)
    assert late[-1] <= STALL_MS, late
    assert late[int(MOSTLY * len(late)) - 1] <= slack_ms, late


class Cluster:
    """Server processes started together, each ready, all stopped at the end."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, args: list[str], port: int) -> str:
        proc = subprocess.Popen([sys.executable, "-m", *args], cwd=REPO,
                                env={**os.environ, "PYTHONPATH": str(REPO)},
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.procs.append(proc)
        proc.url = f"http://127.0.0.1:{port}"  # type: ignore[attr-defined]
        return proc.url  # type: ignore[attr-defined]

    def wait(self) -> None:
        for proc in self.procs:
            wait_ready(proc.url, proc, timeout_s=40)  # type: ignore[attr-defined]

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def ignored_signals(pid: int) -> set[int]:
    """The signals a process ignores (/proc/PID/status `SigIgn`, a hex mask)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigIgn:"):
            mask = int(line.split()[1], 16)
            return {n for n in range(1, 64) if mask >> (n - 1) & 1}
    return set()
