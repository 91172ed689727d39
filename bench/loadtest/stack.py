"""The services under test, started by the load test itself (`--start-stack`): the rule
service, MLLM replicas (the embedded model, the test double `gateway.fakes`, or none), one
latency-profile proxy in front of each replica when a profile is asked for, and the gateway
pointed at whichever of those answers as its MLLM (`--mllm-url` once per replica, so its
replica `mllm-i` is the i-th here). Each is `python -m ...` on 127.0.0.1 on ports free at
start, logging to `<dir>/<name>.log`, stopped gateway first.

Names: with one replica `mllm` and `profile` (as with one MLLM), with several the
gateway's replica names `mllm-0`, `mllm-1`, ... and their proxies `profile-0`, ...
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from cli.up import (
    MLLM_NICE,
    PREPARE_WORKERS,
    child_setup,
    mllm_cpu_idle_flags,
    untrained_floor_flags,
)
from gateway.replicas import replica_name

__all__ = ["MAX_REPLICAS", "MLLM_KINDS", "Stack", "mllm_service_names", "niceness", "plan_stack",
           "profile_service_names", "start_stack"]

MLLM_KINDS = ("embedded", "fake", "none")
MAX_REPLICAS = 16
HOST = "127.0.0.1"

Plan = list[tuple[str, str, list[str]]]  # (name, base URL, `python -m` arguments)


def mllm_service_names(count: int) -> list[str]:
    """The report's names of `count` MLLM replicas: `mllm` for one, else the gateway's
    replica names (`mllm-0`, `mllm-1`, ...)."""
    return ["mllm"] if count == 1 else [replica_name(i) for i in range(count)]


def profile_service_names(count: int) -> list[str]:
    """The names of the profile proxies in front of `count` replicas, in their order."""
    return ["profile"] if count == 1 else [f"profile-{i}" for i in range(count)]


@dataclass
class Stack:
    gateway: str
    rule: str
    mllms: tuple[str, ...] = ()  # every replica's service, in the gateway's order; (): none
    mllm_upstreams: tuple[str, ...] = ()  # what the gateway calls for each: proxy or service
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


def niceness(name: str, replicas: int, mllm_nice: int) -> int:
    """The niceness a stack's service runs at: the MLLM replicas at `mllm_nice`, as `dual-aeb
    up` runs them, and so their profile proxies, which stand for the MLLM's device and link
    (the slow path too); the rest at 0."""
    slow = set(mllm_service_names(replicas)) | set(profile_service_names(replicas))
    return mllm_nice if name in slow else 0


def plan_stack(ports: list[int], log_dir: Path, *, mllm: str, replicas: int,
               profile: str | None, fake_delay_s: float,
               prepare_workers: int = PREPARE_WORKERS,
               mllm_cpu_idle: bool = True) -> tuple[Plan, list[str], list[str]]:
    """The commands, in start order, for `ports` (gateway, rule, then one per replica and
    one per proxy: 2 + 2 * replicas); with the replicas' service URLs and the URLs the
    gateway calls for them. Pure."""
    if mllm not in MLLM_KINDS:
        raise ValueError(f"mllm {mllm!r} is not one of {MLLM_KINDS}")
    if not 1 <= replicas <= MAX_REPLICAS:
        raise ValueError(f"replicas must be in [1, {MAX_REPLICAS}], got {replicas}")
    gw_port, rule_port, *rest = ports
    mllm_ports, proxy_ports = rest[:replicas], rest[replicas:2 * replicas]
    url = f"http://{HOST}:%d"
    serve = ["cli.main", "serve"]
    plan: Plan = [
        ("rule", url % rule_port, [*serve, "rule", "--host", HOST, "--port", str(rule_port)])]
    services: list[str] = []
    upstreams: list[str] = []
    if mllm != "none":
        for name, port in zip(mllm_service_names(replicas), mllm_ports, strict=True):
            command = [*serve, "mllm", "--host", HOST, "--port", str(port),
                       *mllm_cpu_idle_flags(mllm_cpu_idle)] \
                if mllm == "embedded" else \
                ["gateway.fakes", "mllm", "--host", HOST, "--port", str(port), "--behaviour",
                 "healthy", "--delay-s", str(fake_delay_s), "--action", "normal"]
            plan.append((name, url % port, command))
            services.append(url % port)
        upstreams = list(services)
        if profile is not None:
            for i, (name, port) in enumerate(zip(profile_service_names(replicas), proxy_ports,
                                                 strict=True)):
                upstreams[i] = url % port
                plan.append((name, upstreams[i], [
                    "bench.loadtest.profile", "--upstream", services[i], "--profile", profile,
                    "--host", HOST, "--port", str(port)]))
    mllm_flags = [arg for upstream in upstreams for arg in ("--mllm-url", upstream)] \
        or ["--mllm-url", ""]
    plan.append(("gateway", url % gw_port,
                 [*serve, "gateway", "--host", HOST, "--port", str(gw_port), "--rule-url",
                  url % rule_port, *mllm_flags, "--prepare-workers", str(prepare_workers),
                  "--log-path",
                  str(log_dir / "decisions.jsonl"),
                  *untrained_floor_flags(serves_embedded=mllm == "embedded")]))
    return plan, services, upstreams


def start_stack(log_dir: Path, *, mllm: str, profile: str | None, fake_delay_s: float,
                ready_timeout_s: float, replicas: int = 1,
                prepare_workers: int = PREPARE_WORKERS, mllm_nice: int = MLLM_NICE,
                mllm_cpu_idle: bool = True) -> Stack:
    """Start the services (together, the gateway once the rule service is ready, embedded
    replicas after the first is ready: they share its model cache) and wait until each
    answers `/readyz`; stops those started if one fails (RuntimeError / TimeoutError,
    naming its log)."""
    from bench.gateway_latency import free_ports
    from bench.live import wait_ready

    log_dir.mkdir(parents=True, exist_ok=True)
    plan, services, upstreams = plan_stack(
        free_ports(2 + 2 * replicas), log_dir, mllm=mllm, replicas=replicas, profile=profile,
        fake_delay_s=fake_delay_s, prepare_workers=prepare_workers,
        mllm_cpu_idle=mllm_cpu_idle)
    urls = {name: base for name, base, _ in plan}
    stack = Stack(gateway=urls["gateway"], rule=urls["rule"], mllms=tuple(services),
                  mllm_upstreams=tuple(upstreams))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    names = mllm_service_names(replicas)
    mllm_names, first_mllm = set(names), names[0]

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
            elif name in mllm_names and name != first_mllm and mllm == "embedded":
                ready([first_mllm])
            nice = niceness(name, replicas, mllm_nice)
            with open(log_dir / f"{name}.log", "wb") as log:
                stack.procs[name] = subprocess.Popen(
                    [sys.executable, "-m", *command], env=env, stdout=log,
                    stderr=subprocess.STDOUT, preexec_fn=partial(child_setup, nice),
                    process_group=0)  # the load test's session, as `dual-aeb up`'s children
        ready([name for name, _, _ in plan])
    except BaseException:
        stack.stop()
        raise
    return stack
