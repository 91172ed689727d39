"""`dual-aeb up`: children start, become ready, answer, and all stop on Ctrl-C / SIGTERM."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from gw_helpers import REPO, free_port, wait_ready

from cli.up import CURL_BODY


def children_of(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def assert_children_stop(kids: list[int], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while any(alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(k) for k in kids)


def served(pid: int) -> str:
    """Which service a `dual-aeb serve <name>` child runs."""
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    return argv[argv.index(b"serve") + 1].decode()


def run_up(tmp_path: Path, *extra: str, stop: signal.Signals, timeout_s: float) -> None:
    ports = {"gateway": free_port(), "rule": free_port(), "mllm": free_port()}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "up", "--gateway-port", str(ports["gateway"]),
         "--rule-port", str(ports["rule"]), "--mllm-port", str(ports["mllm"]),
         "--log-path", str(tmp_path / "d.jsonl"), "--ready-timeout-s", str(timeout_s), *extra],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL, text=True)
    try:
        gateway = f"http://127.0.0.1:{ports['gateway']}"
        wait_ready(gateway, proc, timeout_s=timeout_s)
        lines = []
        while not lines or "Ctrl-C" not in lines[-1]:  # printed once all are ready
            lines.append(proc.stdout.readline())  # type: ignore[union-attr]
            assert lines[-1], "up ended before it printed its URLs"
        text = "".join(lines)
        assert gateway in text and "curl -s -X POST" in text
        answer = httpx.post(gateway + "/v1/decide", json=CURL_BODY, timeout=10).json()
        assert answer["action"] in ("emergency_braking", "early_warning")
        assert answer["rule"]["critical_agent_id"] == "veh-7"
        kids = children_of(proc.pid)
        assert len(kids) == (2 if "--no-mllm" in extra else 3)
        own = os.getpriority(os.PRIO_PROCESS, 0)
        nice = {served(kid): os.getpriority(os.PRIO_PROCESS, kid) for kid in kids}
        assert nice["rule"] == nice["gateway"] == own
        if "--no-mllm" not in extra:
            assert nice["mllm"] == min(19, own + 10)  # --mllm-nice's default
        proc.send_signal(stop)
        assert proc.wait(timeout=20) == 0
        assert_children_stop(kids)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


def test_up_rule_path_only_stops_on_ctrl_c(tmp_path: Path) -> None:
    run_up(tmp_path, "--no-mllm", stop=signal.SIGINT, timeout_s=40)


@pytest.mark.skipif(importlib.util.find_spec("torch") is None,
                    reason="the MLLM service needs torch")
def test_up_all_three_stops_on_sigterm(tmp_path: Path) -> None:
    run_up(tmp_path, stop=signal.SIGTERM, timeout_s=120)


def test_up_stops_the_rest_when_a_child_dies(tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "up", "--no-mllm", "--gateway-port", str(port),
         "--rule-port", str(free_port()), "--log-path", str(tmp_path / "d.jsonl")],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL)
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc, timeout_s=40)
        kids = children_of(proc.pid)
        os.kill(kids[0], signal.SIGKILL)  # the rule service
        assert proc.wait(timeout=20) == 1
        assert_children_stop(kids)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_up_keeps_the_untrained_embedded_mllm_from_lowering_emergency_brakes(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse

    from cli import up

    parser = argparse.ArgumentParser()
    up.add_arguments(parser)

    def gateway_command(*argv: str) -> list[str]:
        return dict((name, cmd) for name, _, cmd in up._children(parser.parse_args(argv)))[
            "gateway"]

    from services.mllm_aeb import config

    monkeypatch.setattr(config, "EMBEDDED_MODEL_DIR", Path("/nonexistent/default_model"))
    monkeypatch.delenv(up.FLOOR_ENV, raising=False)
    command = gateway_command()
    assert command[command.index("--hard-brake-floor-s") + 1] == str(up.UNTRAINED_MLLM_FLOOR_S)
    assert "--hard-brake-floor-s" not in gateway_command("--model", "/some/checkpoint")
    assert "--hard-brake-floor-s" not in gateway_command("--no-mllm")
    monkeypatch.setenv(up.FLOOR_ENV, "0.5")  # the user's choice wins
    assert "--hard-brake-floor-s" not in gateway_command()


def test_up_leaves_the_floor_to_the_gateway_when_the_trained_model_ships(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import argparse

    from cli import up
    from services.mllm_aeb import config

    (tmp_path / "dual_aeb.json").write_text("{}")
    monkeypatch.setattr(config, "EMBEDDED_MODEL_DIR", tmp_path)
    monkeypatch.delenv(up.FLOOR_ENV, raising=False)
    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    children = {name: cmd for name, _, cmd in up._children(parser.parse_args([]))}
    assert "--hard-brake-floor-s" not in children["gateway"]


def test_up_lowers_the_mllm_services_cpu_priority_only() -> None:
    import argparse

    from cli import up

    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    assert up.niceness(parser.parse_args([])) == {"mllm": 10}
    assert up.niceness(parser.parse_args(["--mllm-nice", "0"])) == {"mllm": 0}
    with pytest.raises(SystemExit):
        parser.parse_args(["--mllm-nice", "-5"])  # raising a priority is not up's to do
    own = os.getpriority(os.PRIO_PROCESS, 0)
    for nice in (0, 7):
        child = up.spawn([sys.executable, "-c", "import time; time.sleep(30)"], nice=nice)
        try:
            assert os.getpriority(os.PRIO_PROCESS, child.pid) == min(19, own + nice)
        finally:
            child.kill()
            child.wait()


def test_up_passes_the_rule_workers_through() -> None:
    import argparse

    from cli import up

    parser = argparse.ArgumentParser()
    up.add_arguments(parser)

    def rule_command(*argv: str) -> list[str]:
        return {name: cmd for name, _, cmd in up._children(parser.parse_args(argv))}["rule"]

    command = rule_command()
    assert command[command.index("--workers") + 1] == "1"
    command = rule_command("--rule-workers", "3")
    assert command[command.index("--workers") + 1] == "3"
    with pytest.raises(SystemExit):
        parser.parse_args(["--rule-workers", "0"])
