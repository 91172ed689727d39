"""`run_when_idle`: every thread of the process at SCHED_IDLE, and the threads it starts later;
`set_autogroup`: what it says when the kernel refuses a session's niceness."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from services.common import cpu

REPO = Path(__file__).resolve().parents[2]

CHILD = """
import os, threading
from pathlib import Path
from services.common.cpu import run_when_idle

def policies():
    return sorted({os.sched_getscheduler(int(t.name)) for t in Path("/proc/self/task").iterdir()})

stop = threading.Event()
before = threading.Thread(target=stop.wait)
before.start()
print(policies(), run_when_idle(), end=" ")
after = threading.Thread(target=stop.wait)
after.start()
print(policies())
stop.set()
"""


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux's SCHED_IDLE")
def test_every_thread_runs_idle_those_started_before_and_after() -> None:
    done = subprocess.run([sys.executable, "-c", CHILD], cwd=REPO, capture_output=True,
                          text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [f"[{os.SCHED_OTHER}]", "True", f"[{os.SCHED_IDLE}]"]


def test_a_session_niceness_the_kernel_refuses_is_said_on_stderr(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture) -> None:
    """No autogroup (no file): nothing to do, nothing said. Refused for now (EAGAIN): tried
    again, then a warning; refused outright: a warning at once."""
    monkeypatch.setattr(cpu, "AUTOGROUP_RETRY_S", 0.0)
    monkeypatch.setattr(cpu, "AUTOGROUP_PATH", str(tmp_path / "none" / "autogroup"))
    cpu.set_autogroup(10)
    assert capfd.readouterr().err == ""
    tries: list[str] = []

    def refused(path: str, mode: str) -> Any:
        tries.append(path)
        raise BlockingIOError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(cpu, "open", refused, raising=False)
    cpu.set_autogroup(10)
    assert len(tries) == cpu.AUTOGROUP_TRIES
    assert "could not lower the session's CPU priority to niceness 10" in capfd.readouterr().err
    monkeypatch.undo()
    monkeypatch.setattr(cpu, "AUTOGROUP_PATH", str(tmp_path))  # a directory: not writable
    cpu.set_autogroup(10)
    assert "Is a directory" in capfd.readouterr().err
