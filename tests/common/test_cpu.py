"""`run_when_idle`: every thread of the process at SCHED_IDLE, and the threads it starts
later."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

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
