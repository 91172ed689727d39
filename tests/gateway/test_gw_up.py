"""`dual-aeb up`: children start, become ready, answer, and all stop on Ctrl-C / SIGTERM."""

from __future__ import annotations

import http.server
import importlib.util
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from gw_helpers import REPO, free_port, ignored_signals, wait_ready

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
        policy = {served(kid): {os.sched_getscheduler(int(task.name))
                                for task in Path(f"/proc/{kid}/task").iterdir()}
                  for kid in kids}
        assert policy["rule"] == policy["gateway"] == {os.SCHED_OTHER}
        if "--no-mllm" not in extra:
            assert nice["mllm"] == min(19, own + 10)  # --mllm-nice's default
            assert policy["mllm"] == {os.SCHED_IDLE}  # every thread (--mllm-cpu-idle)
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


def test_up_fails_when_the_rule_service_cannot_start(tmp_path: Path) -> None:
    """A child that must be up and exits before it was ever ready (here: a setting it
    refuses) ends `up` with 1; restarting would only repeat it."""
    done = subprocess.run(
        [sys.executable, "-m", "cli.main", "up", "--no-mllm", "--gateway-port",
         str(free_port()), "--rule-port", str(free_port()),
         "--log-path", str(tmp_path / "d.jsonl"), "--ready-timeout-s", "40"],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO),
                       "DUAL_AEB_RULE_LIMITS__MAX_AGENTS": "99999"},
        capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert re.search(r"rule exited with status \d+ before it was ready", done.stderr)
    assert "restarted" not in done.stderr


def test_up_refuses_a_port_another_socket_holds(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(
            [sys.executable, "-m", "cli.main", "up", "--no-mllm", "--gateway-port",
             str(free_port()), "--rule-port", str(port), "--log-path", str(tmp_path / "d.jsonl")],
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True,
            text=True, timeout=60)
    assert done.returncode == 1
    assert f"rule: 127.0.0.1:{port} is in use" in done.stderr


def test_up_refuses_a_port_another_server_answers_on(tmp_path: Path) -> None:
    """Another stack's gateway on the port would answer the readiness checks for `up`'s own,
    which then dies on the port and is restarted without end: `up` names the port and exits
    1 before starting anything."""
    class Ready(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.end_headers()

        def log_message(self, *args: object) -> None:
            pass

    with http.server.HTTPServer(("127.0.0.1", 0), Ready) as other:
        threading.Thread(target=other.serve_forever, daemon=True).start()
        port = other.server_address[1]
        done = subprocess.run(
            [sys.executable, "-m", "cli.main", "up", "--no-mllm", "--gateway-port", str(port),
             "--rule-port", str(free_port()), "--log-path", str(tmp_path / "d.jsonl")],
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True,
            text=True, timeout=60)
        other.shutdown()
    assert done.returncode == 1
    assert f"gateway: 127.0.0.1:{port} is in use" in done.stderr
    assert "ready" not in done.stdout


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
    for flags, idle in (([], "true"), (["--no-mllm-cpu-idle"], "false")):
        commands = {name: cmd for name, _, cmd in up._children(parser.parse_args(flags))}
        assert commands["mllm"][-2:] == ["--cpu-idle", idle]
        assert "--cpu-idle" not in commands["rule"] + commands["gateway"]
    assert up.niceness(parser.parse_args([])) == {"mllm": 10}
    assert up.niceness(parser.parse_args(["--mllm-nice", "0"])) == {"mllm": 0}
    with pytest.raises(SystemExit):
        parser.parse_args(["--mllm-nice", "-5"])  # raising a priority is not up's to do
    own = os.getpriority(os.PRIO_PROCESS, 0)
    for nice in (0, 7):
        child = up.spawn([sys.executable, "-c", "import time; time.sleep(30)"], nice=nice)
        try:
            assert os.getpriority(os.PRIO_PROCESS, child.pid) == min(19, own + nice)
            # in up's session (so its scheduling group: the niceness ranks it against the
            # other children), in a process group of its own, which may write to up's
            # terminal under `stty tostop` (SIGTTOU ignored)
            assert (os.getsid(child.pid), os.getpgid(child.pid)) == (os.getsid(0), child.pid)
            assert signal.SIGTTOU in ignored_signals(child.pid)
        finally:
            child.kill()
            child.wait()


def test_under_a_niced_up_every_child_keeps_its_steps_below() -> None:
    """`nice -n 3 dual-aeb up`: the rule service and gateway at 3, the MLLM at 13, all in
    up's session: the MLLM stays `--mllm-nice` steps below them."""
    script = (
        "import os, sys\n"
        "from cli import up\n"
        "kids = [up.spawn([sys.executable, '-c', 'import time; time.sleep(30)'], nice=n)\n"
        "        for n in (0, 10)]\n"
        "try:\n"
        "    print(*[os.getpriority(os.PRIO_PROCESS, k.pid) for k in kids],\n"
        "          *[os.getsid(k.pid) == os.getsid(0) for k in kids])\n"
        "finally:\n"
        "    for k in kids:\n"
        "        k.kill()\n"
        "        k.wait()\n")
    own = os.getpriority(os.PRIO_PROCESS, 0)
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True,
                          text=True, timeout=60, preexec_fn=lambda: os.nice(3),
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [str(min(19, own + 3)), str(min(19, own + 13)), "True",
                                   "True"]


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


# -- the supervisor's pure parts: Backoff and Supervisor with a fake clock and processes ----


class FakeProc:
    """A child process the test kills by setting its return code."""

    pids = iter(range(1000, 10_000))

    def __init__(self, command: tuple[str, ...]) -> None:
        self.command, self.pid, self.returncode = command, next(self.pids), None

    def poll(self) -> int | None:
        return self.returncode


class World:
    """A Supervisor over rule, mllm and gateway, with a clock the test moves, fake
    processes, readiness by URL, and the log and reaped processes recorded."""

    def __init__(self, **kwargs: object) -> None:
        from cli.up import ChildSpec, Supervisor

        self.now = 0.0
        self.spawned: list[FakeProc] = []
        self.ready: set[str] = set()
        self.log: list[str] = []
        self.reaped: list[FakeProc] = []
        specs = [ChildSpec("rule", "rule:", ("serve", "rule")),
                 ChildSpec("mllm", "mllm:", ("serve", "mllm"), nice=10, optional=True),
                 ChildSpec("gateway", "gateway:", ("serve", "gateway"))]
        self.sup = Supervisor(specs, spawn=self.spawn, ready=self.ready.__contains__,
                              log=self.log.append, reap=self.reaped.append,
                              clock=lambda: self.now, **kwargs)  # type: ignore[arg-type]

    def spawn(self, spec: object) -> FakeProc:
        self.spawned.append(FakeProc(spec.command))  # type: ignore[attr-defined]
        return self.spawned[-1]

    def proc(self, name: str) -> FakeProc:
        return self.sup.children[name].proc  # type: ignore[return-value]

    def advance(self, seconds: float, step: float = 0.1) -> None:
        end = self.now + seconds
        while self.now < end - 1e-9:
            self.now = round(self.now + step, 6)
            self.sup.tick()

    def all_up(self) -> None:
        for name in self.sup.names:
            self.sup.start(name)
        self.ready.update({"rule:", "mllm:", "gateway:"})
        self.advance(1.0)
        assert self.sup.unsettled(self.sup.names) == []

    def restart_times(self, name: str, deaths: int) -> list[float]:
        """Kill `name` `deaths` times, each time at once after its restart; the delays."""
        delays = []
        for _ in range(deaths):
            self.proc(name).returncode = -9
            before, died = self.proc(name), self.now
            self.sup.tick()  # the death noticed now
            while self.proc(name) is before:
                self.advance(0.1)
            delays.append(round(self.now - died, 1))
        return delays


def test_backoff_doubles_to_its_cap_and_resets() -> None:
    from cli.up import Backoff

    backoff = Backoff(0.5, 30.0)
    assert [backoff.next() for _ in range(9)] == [0.5, 1, 2, 4, 8, 16, 30, 30, 30]
    backoff.reset()
    assert backoff.next() == 0.5
    for bad in ((0.0, 1.0), (2.0, 1.0)):
        with pytest.raises(ValueError):
            Backoff(*bad)


def test_describe_exit_names_the_signal() -> None:
    from cli.up import describe_exit

    assert describe_exit(1) == "status 1"
    assert describe_exit(-signal.SIGKILL) == "signal SIGKILL"


def test_an_mllm_crash_loop_never_touches_the_rule_service_or_the_gateway() -> None:
    world = World()
    world.all_up()
    rule, gateway = world.proc("rule"), world.proc("gateway")
    world.ready.discard("mllm:")  # each new MLLM dies before it is ready
    delays = world.restart_times("mllm", 8)
    assert delays == [0.5, 1, 2, 4, 8, 16, 30, 30]
    assert (world.proc("rule"), world.proc("gateway")) == (rule, gateway)
    assert {p.command for p in world.spawned[3:]} == {("serve", "mllm")}  # the same argv
    deaths = [line for line in world.log if "exited with signal SIGKILL" in line]
    restarts = [line for line in world.log if line.startswith("mllm restarted")]
    assert len(deaths) == len(restarts) == 8
    assert world.reaped == world.spawned[1:2] + world.spawned[3:-1]  # each dead one's group


def test_a_child_that_stayed_ready_restarts_after_the_first_delay_again() -> None:
    world = World(reset_after_s=10.0)
    world.all_up()
    assert world.restart_times("rule", 3) == [0.5, 1, 2]
    world.advance(5.0)  # ready 5 s: not enough
    assert world.restart_times("rule", 1) == [4]
    world.advance(10.5)
    assert world.restart_times("rule", 1) == [0.5]
    assert any(line.startswith("rule ready again") for line in world.log)


def test_a_rule_service_or_gateway_that_keeps_crashing_is_restarted_forever() -> None:
    world = World()
    world.all_up()
    world.ready.clear()
    assert world.restart_times("gateway", 3) == [0.5, 1, 2]
    assert world.restart_times("rule", 3) == [0.5, 1, 2]  # its own backoff
    assert world.sup.children["gateway"].deaths == 3


def test_only_the_mllm_may_die_before_it_was_ever_ready() -> None:
    from cli.up import StartFailed

    world = World()
    world.sup.start("rule")
    world.sup.start("mllm")
    world.proc("mllm").returncode = 1
    world.advance(0.2)
    assert world.sup.unsettled(["mllm"]) == []  # start-up does not wait for it
    world.advance(0.5)
    assert world.sup.children["mllm"].deaths == 1 and world.proc("mllm").returncode is None
    world.proc("rule").returncode = 1
    with pytest.raises(StartFailed, match="rule exited with status 1 before it was ready"):
        world.advance(0.2)


def test_up_runs_the_gateway_with_its_prepare_workers() -> None:
    import argparse

    from cli import up

    parser = argparse.ArgumentParser()
    up.add_arguments(parser)

    def workers(*argv: str) -> str:
        command = {name: cmd for name, _, cmd in up._children(parser.parse_args(argv))}[
            "gateway"]
        return command[command.index("--prepare-workers") + 1]

    assert workers() == str(up.PREPARE_WORKERS) == "2"
    assert workers("--prepare-workers", "0") == "0"  # through the rule service
    with pytest.raises(SystemExit):
        parser.parse_args(["--prepare-workers", "-1"])
