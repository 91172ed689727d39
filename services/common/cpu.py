"""A process that computes for seconds yields the CPU to those that answer in milliseconds.

    run_when_idle()    # every thread of this process (and each it starts later) at SCHED_IDLE
    set_autogroup(5)   # this process's session (its Linux autogroup) at niceness 5
    lower_priority(5)  # 5 steps below the current niceness, this process's session with it

Niceness alone leaves a low-priority process's thread running when a quick one wakes: the
kernel lets the running thread finish its slice first, and a CPU where it runs counts as
busy when the woken thread looks for one. A SCHED_IDLE thread is preempted as soon as a
normal one wakes on its CPU, and a CPU running only such threads counts as idle when woken
threads are placed (sched(7), SCHED_IDLE). Its share under sustained contention is still
set by its session's or cgroup's weight (niceness, `cpu_shares`). Lowering one's own policy
needs no privilege.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

__all__ = ["lower_priority", "run_when_idle", "set_autogroup"]

# a session's scheduling group and its niceness (Linux with CONFIG_SCHED_AUTOGROUP); an
# unprivileged write may be refused for 100 ms after anyone's last one
AUTOGROUP_PATH = "/proc/self/autogroup"
AUTOGROUP_TRIES = 5
AUTOGROUP_RETRY_S = 0.11


def run_when_idle() -> bool:
    """Put every thread of this process at SCHED_IDLE (threads started later inherit it from
    theirs). False, with a line on stderr, where the system has no such policy."""
    idle = getattr(os, "SCHED_IDLE", None)
    tasks = Path("/proc/self/task")
    if idle is None or not tasks.is_dir():
        print(f"cpu_idle: {sys.platform} has no SCHED_IDLE; the process keeps its policy",
              file=sys.stderr)
        return False
    for task in tasks.iterdir():
        try:
            os.sched_setscheduler(int(task.name), idle, os.sched_param(0))
        except ProcessLookupError:  # the thread ended meanwhile
            pass
    return True


def set_autogroup(nice: int) -> None:
    """Give the calling process's session (its Linux autogroup) the niceness `nice`.

    Where the kernel schedules by autogroup (`/proc/sys/kernel/sched_autogroup_enabled`, on
    by default in most distributions' kernels), CPU time is shared between sessions first
    and a process's own niceness ranks it only within its session. A process in a session
    of its own (`dual-aeb up`'s children, the gateway's prepare workers) would get an equal
    share beside the others by its niceness alone; its session's niceness, kept equal to its
    own, is what ranks it (sched(7), "The autogroup feature"). Without autogroup support
    there is no such file, and the process's niceness is what counts. An unprivileged
    process may set one autogroup niceness per 100 ms, system-wide (EAGAIN otherwise): tried
    again a few times, then a warning on stderr, and the process runs without it.
    """
    error: OSError | None = None
    for _ in range(AUTOGROUP_TRIES):
        try:
            with open(AUTOGROUP_PATH, "w") as group:
                group.write(str(nice))
            return
        except FileNotFoundError:
            return
        except BlockingIOError as exc:  # refused for now: again after the kernel's 100 ms
            error = exc
            time.sleep(AUTOGROUP_RETRY_S)
        except OSError as exc:
            error = exc
            break
    os.write(2, f"could not lower the session's CPU priority to niceness {nice} ({error}); "
                "it shares the CPU equally with the others\n".encode())


def lower_priority(steps: int) -> int:
    """Lower this process's CPU priority by `steps` (threads started later inherit it), and
    its session's with it (`set_autogroup`; a new session starts at 0, so a niceness
    inherited from the parent is set there too). Returns the new niceness."""
    niceness = os.nice(steps)
    if niceness:
        set_autogroup(niceness)
    return niceness
