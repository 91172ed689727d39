"""The services under test, started by the load test itself (`--start-stack`): the rule
service, an MLLM service (the embedded model, the test double `gateway.fakes`, or none),
the latency-profile proxy in front of it when a profile is asked for, and the gateway
pointed at whichever of those answers as its MLLM. Each is `python -m ...` on 127.0.0.1 on
ports free at start, logging to `<dir>/<name>.log`, stopped gateway first.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from cli.up import MLLM_NICE, child_setup, untrained_floor_flags

__all__ = ["MLLM_KINDS", "Stack", "start_stack"]

MLLM_KINDS = ("embedded", "fake", "none")
HOST = "127.0.0.1"



@dataclass
class Stack:
    gateway: str
    rule: str
    mllm: str | None  # the MLLM service itself (its metrics); None: no MLLM
    mllm_upstream: str | None  # what the gateway calls: the proxy, or the service
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def pid(self, name: str) -> int | None:
        proc = self.procs.get(name)
        return proc.pid if proc is not None else None

    def stop(self, grace_s: float = 10.0) -> None:
        for proc in reversed(list(self.procs.values())):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in reversed(list(self.procs.values())):
            try:
                proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def start_stack(log_dir: Path, *, mllm: str, profile: str | None, fake_delay_s: float,
                ready_timeout_s: float) -> Stack:
    """Start the services (together, the gateway once the rule service is ready) and wait
    until each answers `/readyz`; stops those started if one fails (RuntimeError /
    TimeoutError, naming its log)."""
    from bench.gateway_latency import free_ports
    from bench.live import wait_ready

    if mllm not in MLLM_KINDS:
        raise ValueError(f"mllm {mllm!r} is not one of {MLLM_KINDS}")
    log_dir.mkdir(parents=True, exist_ok=True)
    gw_port, rule_port, mllm_port, proxy_port = free_ports(4)
    url = f"http://{HOST}:%d"
    serve = ["cli.main", "serve"]
    plan: list[tuple[str, str, list[str]]] = [
        ("rule", url % rule_port, [*serve, "rule", "--host", HOST, "--port", str(rule_port)])]
    mllm_url = upstream = None
    if mllm != "none":
        mllm_url = upstream = url % mllm_port
        command = [*serve, "mllm", "--host", HOST, "--port", str(mllm_port)] \
            if mllm == "embedded" else \
            ["gateway.fakes", "mllm", "--host", HOST, "--port", str(mllm_port), "--behaviour",
             "healthy", "--delay-s", str(fake_delay_s), "--action", "normal"]
        plan.append(("mllm", mllm_url, command))
        if profile is not None:
            upstream = url % proxy_port
            plan.append(("profile", upstream, ["bench.loadtest.profile", "--upstream", mllm_url,
                                               "--profile", profile, "--host", HOST,
                                               "--port", str(proxy_port)]))
    plan.append(("gateway", url % gw_port,
                 [*serve, "gateway", "--host", HOST, "--port", str(gw_port), "--rule-url",
                  url % rule_port, "--mllm-url", upstream or "", "--log-path",
                  str(log_dir / "decisions.jsonl"),
                  *untrained_floor_flags(serves_embedded=mllm == "embedded")]))
    stack = Stack(gateway=url % gw_port, rule=url % rule_port, mllm=mllm_url,
                  mllm_upstream=upstream)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    urls = {name: base for name, base, _ in plan}

    def ready(names: list[str]) -> None:
        for name in names:
            try:
                wait_ready(urls[name], stack.procs[name], ready_timeout_s)
            except (RuntimeError, TimeoutError) as exc:
                raise type(exc)(f"{name} did not start ({exc}); see {log_dir / name}.log"
                                ) from None

    try:
        for name, _, command in plan:
            if name == "gateway":  # it warms its connections to the rule service at start
                ready(["rule"])
            nice = MLLM_NICE if name == "mllm" else 0  # as `dual-aeb up` runs it
            with open(log_dir / f"{name}.log", "wb") as log:
                stack.procs[name] = subprocess.Popen(
                    [sys.executable, "-m", *command], env=env, stdout=log,
                    stderr=subprocess.STDOUT, preexec_fn=partial(child_setup, nice),
                    start_new_session=True)
        ready([name for name, _, _ in plan])
    except BaseException:
        stack.stop()
        raise
    return stack
