"""A process that computes for seconds yields the CPU to those that answer in milliseconds.

    run_when_idle()    # every thread of this process (and each it starts later) at SCHED_IDLE
    os.nice(5)         # what else runs below the quick path: niceness
    set_slice(0.1)     # the quick thread itself: short slices, so it is due first on waking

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

Against a thread of its own priority that computes (an AD stack's on the same box), a quick
thread that wakes waits out the rest of the other's slice (the kernel's default: 1.4 ms on a
2-CPU machine, more on bigger ones) unless it asked for a shorter slice itself (`set_slice`,
Linux 6.12+): its next deadline then comes first, and it runs at once.
"""

from __future__ import annotations

import ctypes
import os
import platform
import struct
import sys
from pathlib import Path

__all__ = ["custom_slices", "run_when_idle", "set_slice", "slice_ms"]

# sched_setattr(2), sched_getattr(2): x86_64's numbers, and the generic table's (arm64: Jetson)
_SCHED_CALLS = {"x86_64": (314, 315), "aarch64": (274, 275)}
_SCHED_ATTR = struct.Struct("IIQiIQQQ")  # struct sched_attr as first published (48 bytes)
_RUNTIME = 5  # its sched_runtime: a SCHED_OTHER thread's slice [ns] (0: the kernel's)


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


def set_slice(slice_ms: float, tid: int = 0) -> bool:
    """Ask the kernel to run thread `tid` (0: the calling one) in slices of `slice_ms`
    (Linux 6.12+ takes a fair thread's `sched_runtime` as its slice, clamped to 0.1-100 ms;
    0: the kernel's default again), keeping its policy and niceness (a SCHED_IDLE thread
    keeps the kernel's slice). Threads and processes it starts later inherit the slice.
    False, with a line on stderr, where the call is missing or refused; kernels before 6.12
    (`custom_slices`) accept it and keep their own slice. Needs no privilege."""
    call = _sched_calls()
    if call is None:
        return False
    attr = _get_attr(call[1], tid)
    if attr is None:
        return False
    attr[0], attr[_RUNTIME] = _SCHED_ATTR.size, round(slice_ms * 1e6)
    buf = ctypes.create_string_buffer(_SCHED_ATTR.pack(*attr), _SCHED_ATTR.size)
    if _libc().syscall(call[0], tid, buf, 0) != 0:
        return _refused("sched_setattr")
    return True


def slice_ms(tid: int = 0) -> float | None:
    """[ms] the slice thread `tid` (0: the calling one) runs in, or None where it cannot be
    read."""
    call = _sched_calls()
    attr = None if call is None else _get_attr(call[1], tid)
    return None if attr is None else attr[_RUNTIME] / 1e6


def custom_slices() -> bool:
    """Whether this kernel runs a thread in the slice it asks for (Linux 6.12+, on a machine
    whose system call numbers `set_slice` knows)."""
    if _known_calls() is None:
        return False
    major, minor = (int(part) for part in platform.release().split("-")[0].split(".")[:2])
    return (major, minor) >= (6, 12)


def _known_calls() -> tuple[int, int] | None:
    """(sched_setattr, sched_getattr) on this Linux machine; None elsewhere."""
    return _SCHED_CALLS.get(platform.machine()) if sys.platform.startswith("linux") else None


def _sched_calls() -> tuple[int, int] | None:
    call = _known_calls()
    if call is None:
        print(f"cpu slice: no sched_setattr known on {sys.platform} {platform.machine()}; "
              "the thread keeps the kernel's slice", file=sys.stderr)
    return call


def _get_attr(number: int, tid: int) -> list | None:
    buf = ctypes.create_string_buffer(_SCHED_ATTR.size)
    if _libc().syscall(number, tid, buf, _SCHED_ATTR.size, 0) != 0:
        _refused("sched_getattr")
        return None
    return list(_SCHED_ATTR.unpack(buf.raw))


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def _refused(call: str) -> bool:
    print(f"cpu slice: {call} failed ({os.strerror(ctypes.get_errno())}); the thread keeps "
          "its slice", file=sys.stderr)
    return False
