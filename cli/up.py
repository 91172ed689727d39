"""Start the rule service, the MLLM service and the gateway together, on one machine.

    dual-aeb up                      # 127.0.0.1: gateway 8100, rule 8101, MLLM 8102
    dual-aeb up --model DIR          # the MLLM serves DIR instead of the embedded tiny model
    dual-aeb up --no-mllm            # rule path only
    dual-aeb up --rule-workers 2     # the rule service with two worker processes on its port

Each runs as a child process (`dual-aeb serve ...`); this waits until all three answer
/readyz, prints their URLs and a curl example, and on Ctrl-C or SIGTERM stops them
(gateway first, rule service last), each with SIGTERM, then SIGKILL after a grace period.
If a child dies, the others are stopped and the exit status is 1.

The MLLM service runs `--mllm-nice` (10) steps below the others' CPU priority: on one
machine's shared CPU its seconds of compute must not starve the rule service and the
gateway, whose answers are due within milliseconds.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

from services.rule_aeb.config import RuleConfig

__all__ = ["CURL_BODY", "MLLM_NICE", "UNTRAINED_MLLM_FLOOR_S", "add_arguments", "child_setup",
           "niceness", "run", "spawn", "untrained_floor_flags"]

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


class _Stop(Exception):
    """Raised by the signal handler in the waiting loop."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="interface of all three")
    parser.add_argument("--gateway-port", type=int, default=8100)
    parser.add_argument("--rule-port", type=int, default=8101)
    parser.add_argument("--rule-workers", type=_positive, default=1,
                        help="worker processes of the rule service on its one port "
                        "(`dual-aeb serve rule --workers`)")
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
    parser.add_argument("--mllm-nice", type=_niceness, default=MLLM_NICE,
                        help="niceness (0-19) added to the MLLM service's CPU priority, the "
                        "rule service and the gateway keeping this process's: on a shared "
                        "CPU the slow path must not starve the quick one")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected 1 or more, got {value}")
    return value


def _niceness(text: str) -> int:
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
                                       str(args.mllm_port), *model]))
    out.append(("gateway", url % args.gateway_port,
                [*serve, "gateway", "--host", args.host, "--port", str(args.gateway_port),
                 "--rule-url", url % args.rule_port, "--mllm-url", mllm_url,
                 "--log-path", str(args.log_path), *_untrained_floor(args)]))
    return out


def _untrained_floor(args: argparse.Namespace) -> list[str]:
    return untrained_floor_flags(serves_embedded=not args.no_mllm and args.model is None)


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


def child_setup(nice: int) -> None:  # pragma: no cover - in the child, fork to exec
    """Die with the parent (Linux), then lower the CPU priority by `nice` steps."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: die with `up`, even after kill -9
    if nice:
        os.nice(nice)  # before exec: every thread the service starts inherits it


def spawn(command: list[str], *, nice: int = 0) -> subprocess.Popen:
    """Start one child: in its own session (a terminal's Ctrl-C reaches only `up`, which
    stops each child once), dying with `up`, `nice` steps below `up`'s CPU priority."""
    return subprocess.Popen(command, preexec_fn=functools.partial(child_setup, nice),
                            start_new_session=True, env={**os.environ})


def _ready(url: str) -> bool:
    try:
        with urllib.request.urlopen(url + "/readyz", timeout=1.0) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError):
        return False


def _stop(procs: list[tuple[str, subprocess.Popen]], grace_s: float) -> None:
    for _, proc in reversed(procs):  # gateway first: it stops taking requests
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    end = time.monotonic() + grace_s
    for name, proc in reversed(procs):
        try:
            proc.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            print(f"dual-aeb up: {name} ignored SIGTERM for {grace_s} s; killing it",
                  file=sys.stderr)
            proc.kill()
            proc.wait()


def run(args: argparse.Namespace) -> int:
    def on_signal(signum: int, _frame: object) -> None:
        raise _Stop(signal.Signals(signum).name)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    procs: list[tuple[str, subprocess.Popen]] = []
    status = 0
    urls: list[tuple[str, str, subprocess.Popen]] = []
    try:
        nice = niceness(args)
        for name, url, command in _children(args):
            proc = spawn(command, nice=nice.get(name, 0))
            procs.append((name, proc))
            urls.append((name, url, proc))
            if name == "rule":  # the gateway warms its connections to it at start-up
                _wait_ready(urls[-1:], args.ready_timeout_s)
        _wait_ready(urls, args.ready_timeout_s)
        gateway = urls[-1][1]
        for name, url, _ in urls:
            print(f"dual-aeb up: {name:8s} {url}  (docs {url}/docs)")
        print(f"dual-aeb up: decision log {args.log_path}")
        if _untrained_floor(args):
            print(f"dual-aeb up: the embedded MLLM is untrained, so the gateway's safety floor "
                  f"is {UNTRAINED_MLLM_FLOOR_S} s (no rule emergency brake with contact within "
                  f"{UNTRAINED_MLLM_FLOOR_S} s can be lowered); set {FLOOR_ENV} to choose")
        print("try:\n  curl -s -X POST " + gateway + "/v1/decide -H 'content-type: "
              "application/json' -d '" + json.dumps(CURL_BODY, separators=(",", ":")) + "'")
        print("dual-aeb up: Ctrl-C stops all three", flush=True)
        while True:
            for name, proc in procs:
                if proc.poll() is not None:
                    print(f"dual-aeb up: {name} exited with {proc.returncode}; stopping",
                          file=sys.stderr)
                    return 1
            time.sleep(0.2)
    except _Stop as stop:
        print(f"dual-aeb up: {stop}, stopping", file=sys.stderr, flush=True)
    except (RuntimeError, TimeoutError) as exc:
        print(f"dual-aeb up: {exc}", file=sys.stderr)
        status = 1
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut shutdown
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _stop(procs, args.grace_s)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return status


def _wait_ready(urls: list[tuple[str, str, subprocess.Popen]], timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    waiting = list(urls)
    while waiting:
        for item in list(waiting):
            name, url, proc = item
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {proc.returncode} before it was ready")
            if _ready(url):
                waiting.remove(item)
        if waiting and time.monotonic() > end:
            raise TimeoutError(f"not ready after {timeout_s} s: "
                               + ", ".join(name for name, _, _ in waiting))
        if waiting:
            time.sleep(0.2)
