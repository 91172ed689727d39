"""`run_when_idle`: every thread of the process at SCHED_IDLE, and the threads it starts
later; `set_slice`: a thread's own CPU slice, kept by what it starts, and its policy kept."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.common.cpu import custom_slices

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


SLICES = """
import os, threading
from services.common.cpu import set_slice, slice_ms

default = slice_ms()
os.nice(2)
assert set_slice(0.3)
seen = {}
thread = threading.Thread(target=lambda: seen.update(thread=slice_ms()))
thread.start()
thread.join()
print(default, slice_ms(), seen["thread"], os.getpriority(os.PRIO_PROCESS, 0), end=" ")
assert set_slice(0)
print(slice_ms() == default)
"""


@pytest.mark.skipif(not custom_slices(), reason="Linux 6.12's custom slices")
def test_a_thread_asks_for_its_own_slice_and_what_it_starts_keeps_it() -> None:
    done = subprocess.run([sys.executable, "-c", SLICES], cwd=REPO, capture_output=True,
                          text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr
    default, own, thread, nice, back = done.stdout.split()
    assert float(default) >= 0.1 and (own, thread) == ("0.3", "0.3")
    assert int(nice) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 2)  # niceness kept
    assert back == "True"  # 0: the kernel's own slice again
