"""A process that computes for seconds yields the CPU to those that answer in milliseconds.

    run_when_idle()    # every thread of this process (and each it starts later) at SCHED_IDLE
    os.nice(5)         # what else runs below the quick path: niceness

Niceness alone leaves a low-priority process's thread running when a quick one wakes: the
kernel lets the running thread finish its slice first, and a CPU where it runs counts as
busy when the woken thread looks for one. A SCHED_IDLE thread is preempted as soon as a
normal one wakes on its CPU, and a CPU running only such threads counts as idle when woken
threads are placed (sched(7), SCHED_IDLE). Lowering one's own policy needs no privilege.

Both hold between threads of one scheduling group. Linux groups CPU time by session
(autogroup, sched(7)) or by cgroup before it weighs threads, and across groups a thread
ranks by its group: a SCHED_IDLE thread in a session of its own is a normal one to a thread
waking in another session, preempted only at the next scheduler tick (4 ms at 250 Hz;
`python -m bench.idle_wakeup` measures it), and a niceness counts only against the threads
of its own session. So the processes of one deployment share one session: `dual-aeb up`
and the load test's stack keep their children in their own (each child in a process group
of its own, for signals), and the gateway keeps its prepare workers in its.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["run_when_idle"]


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
