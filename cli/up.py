"""Start the rule service, the MLLM service and the gateway together, on one machine, and
keep them up.

    dual-aeb up                      # 127.0.0.1: gateway 8100, rule 8101, MLLM 8102
    dual-aeb up --model DIR          # the MLLM serves DIR instead of the embedded tiny model
    dual-aeb up --no-mllm            # rule path only
    dual-aeb up --rule-workers 2     # the rule service with two worker processes on its port
    dual-aeb up --prepare-workers 0  # the gateway calls the rule service for every decision

The gateway runs with `--prepare-workers` (2): processes of its own that parse each request
and make its rule decision (`gateway.prepare_workers`), so the rule service, still up for
clients of its own, is not called on the decide path.

Each runs as a direct child process (`dual-aeb serve ...`, in `up`'s session, in a process
group of its own); this waits
until all three answer /readyz, prints their URLs and a curl example, then supervises them
until Ctrl-C or SIGTERM, which stop them (gateway first, rule service last), each with
SIGTERM, then SIGKILL after `--grace-s`.

Restart policy: a child that exits while `up` runs is restarted with the same command after
a backoff of `--restart-initial-s` (0.5 s), doubling with each consecutive death up to
`--restart-max-s` (30 s), and back to the initial delay once the child has stayed ready for
`--restart-reset-s` (60 s). Every child is restarted, without limit and whatever the others
do: an MLLM crash loop never stops the rule service or the gateway (the slow path is
optional; meanwhile the gateway answers with the rule decision, `mllm_unavailable`), a rule
service that keeps crashing is restarted as long (meanwhile the gateway decides in-process,
`rule_service_unavailable`), and so is a gateway (nothing answers /v1/decide while it is
down). Each death (with its exit status) and each restart is a line on stderr. The exception
is start-up: a port another socket holds ends `up` with status 1 before anything starts
(another server there would answer the readiness checks), and a rule service or gateway that
exits before it was ever ready (a setting it refuses) does too, restarting would only repeat
it; an MLLM that does so is
restarted like any other death, and `up` goes on with the rule path. So `up` exits only on
Ctrl-C / SIGTERM (status 0) or a failed start-up (1). A dead child's leftover processes (the
rule service's workers after a kill -9 of their parent) are killed with its process group
before it is restarted. `up` watches exits, not health: a child that hangs is not restarted.

The MLLM service runs `--mllm-nice` (10) steps below the others' CPU priority: on one
machine's shared CPU its seconds of compute must not starve the rule service and the
gateway, whose answers are due within milliseconds. Its threads also run at SCHED_IDLE
(`--mllm-cpu-idle`, on by default): any other process that wakes on their CPU preempts them
at once, where niceness alone lets them finish a slice. Both hold because the children
share `up`'s session: the kernel weighs sessions (autogroups) against each other before
their threads, and across sessions an idle thread yields only at the next tick
(`services/common/cpu.py`).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from services.rule_aeb.config import RuleConfig

__all__ = ["CURL_BODY", "MLLM_NICE", "RESTART_INITIAL_S", "RESTART_MAX_S", "RESTART_RESET_S",
           "UNTRAINED_MLLM_FLOOR_S", "Backoff", "ChildSpec", "StartFailed", "Supervisor",
           "add_arguments", "child_setup", "describe_exit", "mllm_cpu_idle_flags", "niceness",
           "run", "spawn", "untrained_floor_flags"]

PLAN = [{"t": 0.5 * i, "x": 5.0 * i, "y": 0.0} for i in range(1, 7)]
CURL_BODY = {"stream_id": "car-1", "timestamp": 0.0, "budget_ms": 50, "scene": {
    "ego": {"speed": 10.0}, "plan": PLAN,
    "agents": [{"id": "veh-7", "category": "vehicle", "x": 15.0, "y": 0.0, "heading": 0.0,
                "length": 4.5, "width": 1.8, "attributes": {"color": "black"}}]}}


# [s] the gateway's safety floor while the embedded tiny MLLM (untrained) serves: the rule's
# default emergency_time, so that under the default graded policy its verdicts may escalate
# but never lower a rule emergency brake (a request with policy "paper" or a longer
# emergency_time can brake for contact further out, and that brake can still be lowered)
UNTRAINED_MLLM_FLOOR_S: float = RuleConfig.model_fields["emergency_time"].default
FLOOR_ENV = "DUAL_AEB_GATEWAY_HARD_BRAKE_FLOOR_S"
# niceness added to the MLLM child: its seconds of compute yield to the millisecond path
MLLM_NICE = 10
# the gateway's prepare workers (gateway.prepare_workers): one per vCPU of a small edge box,
# so that parsing and the rule decision run beside the gateway's loop, not through the rule
# service (docs/loadtest.md, "Results")
PREPARE_WORKERS = 2
# [s] the restart backoff: the first delay, its cap, and how long a restarted child must stay
# ready before its next death waits the first delay again (the flags' defaults)
RESTART_INITIAL_S = 0.5
RESTART_MAX_S = 30.0
RESTART_RESET_S = 60.0
# [s] how often the supervisor looks for dead children, and probes one not yet ready
TICK_S = 0.2
PROBE_EVERY_S = 0.5


class _Stop(Exception):
    """Ctrl-C or SIGTERM arrived: the waiting loops end and the children are stopped."""


class StartFailed(RuntimeError):
    """A child that must be up exited before it was ever ready: `up` cannot start."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="interface of all three")
    parser.add_argument("--gateway-port", type=int, default=8100)
    parser.add_argument("--rule-port", type=int, default=8101)
    parser.add_argument("--rule-workers", type=_positive, default=1,
                        help="worker processes of the rule service on its one port "
                        "(`dual-aeb serve rule --workers`)")
    parser.add_argument("--prepare-workers", type=workers_value, default=PREPARE_WORKERS,
                        help="the gateway's processes that parse each request and make its "
                        "rule decision (`dual-aeb serve gateway --prepare-workers`); 0: the "
                        "gateway calls the rule service for it")
    parser.add_argument("--mllm-port", type=int, default=8102)
    parser.add_argument("--model", type=Path, default=None,
                        help="MLLM model directory (default: the trained model shipped in the "
                        "package, else the untrained tiny model)")
    parser.add_argument("--no-mllm", action="store_true",
                        help="start no MLLM service; the gateway runs the rule path only")
    parser.add_argument("--log-path", type=Path, default=Path("decisions.jsonl"),
                        help="the gateway's decision log")
    parser.add_argument("--ready-timeout-s", type=float, default=300.0,
                        help="[s] how long to wait for readiness (the first start builds the "
                        "tiny model)")
    parser.add_argument("--grace-s", type=float, default=10.0,
                        help="[s] SIGTERM to SIGKILL on shutdown")
    parser.add_argument("--mllm-nice", type=niceness_value, default=MLLM_NICE,
                        help="niceness (0-19) added to the MLLM service's CPU priority, the "
                        "rule service and the gateway keeping this process's: on a shared "
                        "CPU the slow path must not starve the quick one")
    parser.add_argument("--mllm-cpu-idle", action=argparse.BooleanOptionalAction,
                        default=True,
                        help="run the MLLM service's threads at SCHED_IDLE (`dual-aeb serve "
                        "mllm --cpu-idle true`): any other process that wakes preempts them "
                        "at once")
    parser.add_argument("--restart-initial-s", type=_seconds, default=RESTART_INITIAL_S,
                        help="[s] delay before restarting a child that exited; doubles with "
                        "each consecutive death")
    parser.add_argument("--restart-max-s", type=_seconds, default=RESTART_MAX_S,
                        help="[s] the longest delay before a restart")
    parser.add_argument("--restart-reset-s", type=_seconds, default=RESTART_RESET_S,
                        help="[s] a child ready this long restarts after the initial delay "
                        "again")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected 1 or more, got {value}")
    return value


def workers_value(text: str) -> int:
    """argparse type: a count of worker processes, 0 to 64."""
    value = int(text)
    if not 0 <= value <= 64:
        raise argparse.ArgumentTypeError(f"expected 0 to 64, got {value}")
    return value


def _seconds(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected seconds above 0, got {text}")
    return value


def niceness_value(text: str) -> int:
    """argparse type: a niceness, 0 to 19."""
    value = int(text)
    if not 0 <= value <= 19:
        raise argparse.ArgumentTypeError(f"expected 0 to 19, got {value}")
    return value


def niceness(args: argparse.Namespace) -> dict[str, int]:
    """Niceness added to each child's CPU priority (children not named: 0)."""
    return {"mllm": args.mllm_nice}


def _children(args: argparse.Namespace) -> list[tuple[str, str, list[str]]]:
    """(name, base URL, command) in start order."""
    serve = [sys.executable, "-m", "cli.main", "serve"]
    url = f"http://{args.host}:%d"
    out = [("rule", url % args.rule_port,
            [*serve, "rule", "--host", args.host, "--port", str(args.rule_port),
             "--workers", str(args.rule_workers)])]
    mllm_url = "" if args.no_mllm else url % args.mllm_port
    if not args.no_mllm:
        model = ["--model", str(args.model)] if args.model else []
        out.append(("mllm", mllm_url, [*serve, "mllm", "--host", args.host, "--port",
                                       str(args.mllm_port), *model,
                                       *mllm_cpu_idle_flags(args.mllm_cpu_idle)]))
    out.append(("gateway", url % args.gateway_port,
                [*serve, "gateway", "--host", args.host, "--port", str(args.gateway_port),
                 "--rule-url", url % args.rule_port, "--mllm-url", mllm_url,
                 "--prepare-workers", str(args.prepare_workers),
                 "--log-path", str(args.log_path), *_untrained_floor(args)]))
    return out


def _specs(args: argparse.Namespace) -> list[ChildSpec]:
    """The children to supervise, in start order: the MLLM the one that may be down."""
    nice = niceness(args)
    return [ChildSpec(name, url, tuple(command), nice=nice.get(name, 0),
                      optional=name == "mllm") for name, url, command in _children(args)]


def _untrained_floor(args: argparse.Namespace) -> list[str]:
    return untrained_floor_flags(serves_embedded=not args.no_mllm and args.model is None)


def mllm_cpu_idle_flags(idle: bool) -> list[str]:
    """`dual-aeb serve mllm`'s flag for `--mllm-cpu-idle` (every thread at SCHED_IDLE)."""
    return ["--cpu-idle", "true" if idle else "false"]


def untrained_floor_flags(*, serves_embedded: bool) -> list[str]:
    """The gateway's floor flag when the MLLM serves the embedded model, that model is the
    untrained tiny one (a checkout without the shipped trained model) and the user set no
    floor: its random verdicts must not cancel a rule emergency brake. With the trained
    default model the gateway's own floor applies."""
    from services.mllm_aeb.config import EMBEDDED_MODEL_DIR

    if not serves_embedded or FLOOR_ENV in os.environ:
        return []
    if (EMBEDDED_MODEL_DIR / "dual_aeb.json").is_file():
        return []
    return ["--hard-brake-floor-s", str(UNTRAINED_MLLM_FLOOR_S)]


# -- the supervisor: pure, its clock, spawn, probe and log injected ------------------------


class Backoff:
    """Delays before consecutive restarts: `initial_s`, times `factor` with each `next()`, at
    most `cap_s`; `reset()` starts over (a child that stayed up is not in a crash loop)."""

    def __init__(self, initial_s: float = RESTART_INITIAL_S, cap_s: float = RESTART_MAX_S,
                 factor: float = 2.0) -> None:
        if not 0 < initial_s <= cap_s or factor < 1:
            raise ValueError(f"need 0 < initial ({initial_s}) <= cap ({cap_s}), factor >= 1")
        self.initial_s, self.cap_s, self.factor = initial_s, cap_s, factor
        self._next = initial_s

    def next(self) -> float:
        """The delay before this restart; the following one is longer, up to the cap."""
        delay = self._next
        self._next = min(self.cap_s, delay * self.factor)
        return delay

    def reset(self) -> None:
        self._next = self.initial_s


@dataclass(frozen=True)
class ChildSpec:
    """One service `up` runs: `command` is the same argv on every (re)start."""

    name: str
    url: str
    command: tuple[str, ...]
    nice: int = 0
    optional: bool = False  # may die before its first readiness without failing start-up


class Proc(Protocol):
    """What the supervisor needs of a child process (a `subprocess.Popen`)."""

    pid: int
    returncode: int | None

    def poll(self) -> int | None: ...


@dataclass(eq=False)
class Child:
    """A spec and the state of its current process."""

    spec: ChildSpec
    backoff: Backoff
    proc: Proc | None = None  # None: not started yet
    ready_since: float | None = None  # this process answered /readyz at (None: not yet)
    was_ready: bool = False  # any process of this child ever was
    restart_at: float | None = None  # dead, to be restarted then
    deaths: int = 0
    probed_at: float = field(default=float("-inf"))

    @property
    def settled(self) -> bool:
        """Ready, or an optional child that died: start-up need not wait for it."""
        return self.ready_since is not None or (self.spec.optional and self.deaths > 0)


def describe_exit(code: int) -> str:
    """A Popen return code in words: 'status 1', 'signal SIGKILL'."""
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"signal {signal.Signals(-code).name}"
        return f"signal {-code}"
    return f"status {code}"


class Supervisor:
    """Keeps each child running: `tick()` notes readiness, restarts the dead after their
    backoff and reports both through `log`. No sleeping, no signals: the shell calls `tick()`
    every `TICK_S`. Each child has its own backoff, so one's crash loop delays no other."""

    def __init__(self, specs: Sequence[ChildSpec], *, spawn: Callable[[ChildSpec], Proc],
                 ready: Callable[[str], bool], log: Callable[[str], None],
                 reap: Callable[[Proc], None] = lambda proc: None,
                 clock: Callable[[], float] = time.monotonic,
                 backoff: Callable[[], Backoff] = Backoff,
                 reset_after_s: float = RESTART_RESET_S,
                 probe_every_s: float = PROBE_EVERY_S) -> None:
        self.children = {s.name: Child(s, backoff()) for s in specs}
        self._spawn, self._ready, self._log, self._reap = spawn, ready, log, reap
        self._clock, self._reset_after_s, self._probe_every_s = clock, reset_after_s, probe_every_s

    @property
    def names(self) -> list[str]:
        return list(self.children)

    def start(self, name: str) -> None:
        """Start `name`'s process now (its first start, or a restart)."""
        child = self.children[name]
        child.proc = self._spawn(child.spec)
        child.ready_since, child.restart_at = None, None
        child.probed_at = float("-inf")

    def tick(self) -> None:
        """One look at every started child; raises StartFailed (see the class)."""
        for child in self.children.values():
            if child.proc is not None:
                self._check(child, self._clock())

    def unsettled(self, names: Sequence[str]) -> list[str]:
        """Those of `names` start-up still waits for."""
        return [n for n in names if not self.children[n].settled]

    def is_ready(self, name: str) -> bool:
        return self.children[name].ready_since is not None

    def processes(self) -> list[tuple[str, Proc]]:
        """(name, current process) of every started child, in start order."""
        return [(c.spec.name, c.proc) for c in self.children.values() if c.proc is not None]

    def _check(self, child: Child, now: float) -> None:
        name, proc = child.spec.name, child.proc
        assert proc is not None
        if child.restart_at is not None:
            if now >= child.restart_at:
                self.start(name)
                self._log(f"{name} restarted (pid {child.proc.pid}, restart {child.deaths})")
            return
        code = proc.poll()
        if code is not None:
            self._reap(proc)
            if not child.was_ready and not child.spec.optional:
                raise StartFailed(f"{name} exited with {describe_exit(code)} before it was "
                                  "ready")
            child.deaths += 1
            delay = child.backoff.next()
            child.ready_since, child.restart_at = None, now + delay
            self._log(f"{name} (pid {proc.pid}) exited with {describe_exit(code)}; restart "
                      f"{child.deaths} in {delay:g} s")
            return
        if child.ready_since is None:
            if now - child.probed_at >= self._probe_every_s:
                child.probed_at = now
                if self._ready(child.spec.url):
                    child.ready_since = self._clock()
                    if child.deaths:
                        self._log(f"{name} ready again (pid {proc.pid})")
                    child.was_ready = True
        elif now - child.ready_since >= self._reset_after_s:
            child.backoff.reset()


# -- the I/O shell -------------------------------------------------------------------------


def child_setup(nice: int) -> None:  # pragma: no cover - in the child, fork to exec
    """Die with the parent (Linux), write to `up`'s terminal from a process group of its
    own even under `stty tostop` (SIGTTOU ignored: else its first log line stops it), then
    lower the CPU priority by `nice` steps."""
    signal.signal(signal.SIGTTOU, signal.SIG_IGN)  # (kept across exec)
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: die with `up`, even after kill -9
    os.nice(nice)  # before exec: every thread the service starts inherits it


def spawn(command: list[str], *, nice: int = 0) -> subprocess.Popen:
    """Start one child: in `up`'s session (so that the kernel ranks it by its own
    niceness and policy against the others, `services/common/cpu.py`), in a process group
    of its own (a terminal's Ctrl-C reaches only `up`, which stops each child once; the
    group is the child's to kill), dying with `up`, `nice` steps below `up`'s CPU priority.
    PR_SET_PDEATHSIG follows the spawning thread, so `up` spawns from its main thread only."""
    return subprocess.Popen(command, preexec_fn=functools.partial(child_setup, nice),
                            process_group=0, env={**os.environ})


def _spawn_spec(spec: ChildSpec) -> subprocess.Popen:
    return spawn(list(spec.command), nice=spec.nice)


def _reap_group(proc: Proc) -> None:
    """SIGKILL what is left of a dead child's process group (see `spawn`)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)


def _ready(url: str) -> bool:
    try:
        with urllib.request.urlopen(url + "/readyz", timeout=1.0) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError):
        return False


def _say(text: str) -> None:
    print(f"dual-aeb up: {text}", file=sys.stderr, flush=True)


def _stop(procs: Sequence[tuple[str, subprocess.Popen]], grace_s: float) -> None:
    """SIGTERM the running ones, gateway first, then SIGKILL any left after `grace_s`; each
    one's process group goes with it (a child that died before was reaped then)."""
    procs = [(name, proc) for name, proc in procs if proc.poll() is None]
    for _, proc in reversed(procs):  # gateway first: it stops taking requests
        proc.send_signal(signal.SIGTERM)
    end = time.monotonic() + grace_s
    for name, proc in reversed(procs):
        try:
            proc.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            _say(f"{name} ignored SIGTERM for {grace_s} s; killing it")
            proc.kill()
            proc.wait()
        _reap_group(proc)


def _wait_settled(sup: Supervisor, names: list[str], timeout_s: float,
                  stop: list[str]) -> list[str]:
    """Tick until every one of `names` is settled; returns the optional ones still not ready
    at the timeout (the MLLM may come later), raises TimeoutError for any other."""
    end = time.monotonic() + timeout_s
    while True:
        if stop:
            raise _Stop(stop[0])
        sup.tick()
        waiting = sup.unsettled(names)
        if not waiting:
            return []
        if time.monotonic() > end:
            if any(not sup.children[n].spec.optional for n in waiting):
                raise TimeoutError(f"not ready after {timeout_s} s: " + ", ".join(waiting))
            return waiting
        time.sleep(TICK_S)


def ports_in_use(specs: Sequence[ChildSpec]) -> list[str]:
    """'NAME: HOST:PORT is in use' for each child whose address another socket holds: bound
    as the child will bind it (uvicorn sets SO_REUSEADDR), and released at once."""
    taken = []
    for spec in specs:
        try:
            parts = urllib.parse.urlsplit(spec.url)
            host, port = parts.hostname or "127.0.0.1", parts.port
        except ValueError:  # (not a URL this can read: the child's own bind will tell)
            continue
        try:
            family = socket.AF_INET6 if ":" in host else socket.AF_INET
            with socket.socket(family, socket.SOCK_STREAM) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                probe.bind((host, port or 0))
        except OSError as exc:
            taken.append(f"{spec.name}: {host}:{port} is in use ({exc.strerror or exc})")
    return taken


def run(args: argparse.Namespace) -> int:
    try:
        Backoff(args.restart_initial_s, args.restart_max_s)
    except ValueError as exc:
        _say(f"--restart-initial-s / --restart-max-s: {exc}")
        return 2
    stop: list[str] = []

    def on_signal(signum: int, _frame: object) -> None:
        stop.append(signal.Signals(signum).name)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    specs = _specs(args)
    taken = ports_in_use(specs)
    if taken:  # (another server there would answer the readiness checks for the children)
        _say("; ".join(taken))
        return 1
    sup = Supervisor(specs, spawn=_spawn_spec, ready=_ready, log=_say, reap=_reap_group,
                     backoff=lambda: Backoff(args.restart_initial_s, args.restart_max_s),
                     reset_after_s=args.restart_reset_s)
    status = 0
    try:
        first, *rest = sup.names
        sup.start(first)  # the rule service: the gateway warms its connections to it
        _wait_settled(sup, [first], args.ready_timeout_s, stop)
        for name in rest:
            sup.start(name)
        _wait_settled(sup, sup.names, args.ready_timeout_s, stop)
        urls = [(c.spec.name, c.spec.url) for c in sup.children.values()]
        for name, url in urls:
            print(f"dual-aeb up: {name:8s} {url}  (docs {url}/docs)")
        print(f"dual-aeb up: decision log {args.log_path}")
        if _untrained_floor(args):
            print(f"dual-aeb up: the embedded MLLM is untrained, so the gateway's safety floor "
                  f"is {UNTRAINED_MLLM_FLOOR_S} s (no rule emergency brake with contact within "
                  f"{UNTRAINED_MLLM_FLOOR_S} s can be lowered); set {FLOOR_ENV} to choose")
        print("try:\n  curl -s -X POST " + urls[-1][1] + "/v1/decide -H 'content-type: "
              "application/json' -d '" + json.dumps(CURL_BODY, separators=(",", ":")) + "'")
        print("dual-aeb up: Ctrl-C stops all three", flush=True)
        for name in (n for n in sup.names if not sup.is_ready(n)):
            _say(f"{name} is not ready yet; the gateway answers on the rule path until it is")
        while not stop:
            sup.tick()
            time.sleep(TICK_S)
        raise _Stop(stop[0])
    except _Stop as why:
        _say(f"{why}, stopping")
    except (StartFailed, TimeoutError, OSError) as exc:
        _say(str(exc))
        status = 1
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut shutdown
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _stop(sup.processes(), args.grace_s)  # type: ignore[arg-type]  # spawn's Popens
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return status
