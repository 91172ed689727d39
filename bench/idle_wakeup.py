"""How late a quick thread wakes where a SCHED_IDLE process holds every CPU, by the spinners'
session or cgroup and its weight; and where normal threads of its own priority do, by the
quick thread's CPU slice.

    python -m bench.idle_wakeup [--period-ms 5] [--work-ms 1] [--wakes 1500] [--repeats 2]

This thread sleeps to a fixed schedule (every `--period-ms`), works `--work-ms` in Python
at each wake, and records how late each wake came: with the CPUs otherwise idle; with one
SCHED_IDLE spinner per CPU in this process's session; with the same spinners in a session
of their own, as a separately started MLLM would be, at that session's default weight and
at autogroup nice 19; and, where the cgroup v1 `cpu` controller is writable (as root here),
with this process in a cgroup of its own at the default 1024 cpu.shares and the spinners in
another at 1024, 110 and 2, as the compose file's containers are. Linux weighs scheduling
groups (sessions under autogroup, cgroups) before their threads: a SCHED_IDLE thread is
preempted at once for a woken normal thread of its own group, and across groups only when
its group's weight is low enough for the woken group to be due first; at an equal weight the
woken thread waits for the next scheduler tick. That is why `dual-aeb up`, the load test's
stack and the gateway's prepare workers keep one session (`services/common/cpu.py`), and why
the compose file gives every MLLM container the least CPU weight. Against normal spinners
of its own priority in its session, the waking thread waits out the running one's slice
(the kernel's, 1.4 ms on 2 CPUs) unless it asked for a short one itself (Linux 6.12+,
`services.common.cpu.set_slice`), as the gateway's event loop can (`loop_slice_ms`).
Arms alternate within each repeat, so a drift of the machine's speed reaches every row
alike; an arm this machine cannot set up prints n/a.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from bench.machine import machine
from bench.prepare_gaps import spin
from services.common.cpu import custom_slices, set_slice

__all__ = ["ARMS", "main"]

CPU_CGROUP = Path("/sys/fs/cgroup/cpu")  # the cgroup v1 cpu controller, where mounted
SHORT_SLICE_MS = 0.1  # [ms] a short slice, as `loop_slice_ms` may ask for
# arm -> the cpu.shares of the spinners' cgroup (this process's: 1024)
_SHARES = {"spinners in a cgroup at cpu.shares 1024": 1024,
           "spinners in a cgroup at cpu.shares 110": 110,
           "spinners in a cgroup at cpu.shares 2": 2}
# arm -> the autogroup niceness of the spinners' session (None: left as it is)
_SESSIONS = {"no spinner": None, "spinners in this session": None,
             "spinners in a session of their own": None,
             "spinners in a session of their own at autogroup nice 19": 19}
# arm -> the slice [ms] this thread asks for against normal spinners (0: the kernel's)
_SLICES = {"normal spinners in this session": 0.0,
           f"normal spinners in this session, this thread at a {SHORT_SLICE_MS} ms slice":
           SHORT_SLICE_MS}
ARMS = (*_SESSIONS, *_SHARES, *_SLICES)

_MARK = "# bench.idle_wakeup spinner\n"  # in each spinner's command line
_SPIN = (_MARK + "import os, sys\n"
         "if len(sys.argv) > 1:  # this session's autogroup niceness\n"
         "    with open('/proc/self/autogroup', 'w') as f:\n"
         "        f.write(sys.argv[1])\n"
         "os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))\n"
         "while True:\n"
         "    pass\n")


def _lateness_ms(period_s: float, work_s: float, wakes: int) -> np.ndarray:
    """[ms] how late each of `wakes` scheduled wake-ups came."""
    late = np.empty(wakes)
    due = time.perf_counter()
    for k in range(wakes):
        due += period_s
        left = due - time.perf_counter()
        if left > 0:
            time.sleep(left)
        woke = time.perf_counter()
        late[k] = (woke - due) * 1e3
        spin(work_s)
    return late


def _spinners(*, new_session: bool, nice: int | None = None, idle: bool = True
              ) -> list[subprocess.Popen]:
    """One spinner per CPU: SCHED_IDLE, or (`idle` false) at this process's priority."""
    code = _SPIN if idle else _MARK + "while True:\n    pass\n"
    extra = [] if nice is None else [str(nice)]
    return [subprocess.Popen([sys.executable, "-c", code, *extra],
                             start_new_session=new_session)
            for _ in range(os.cpu_count() or 1)]


@contextlib.contextmanager
def _cgroups(shares: int) -> Iterator[Path]:
    """This process in a new cpu cgroup at 1024 shares, and a second one at `shares` for the
    spinners (yielded); both removed afterwards, this process back where it was."""
    own = CPU_CGROUP / f"dual-aeb-idle-wakeup-{os.getpid()}"
    other = CPU_CGROUP / f"dual-aeb-idle-wakeup-{os.getpid()}-spinners"
    back = CPU_CGROUP / _cpu_cgroup_of(os.getpid()).lstrip("/")
    with contextlib.ExitStack() as undo:  # (unwound in reverse: back first, then the groups)
        for group in (own, other):
            group.mkdir()
            undo.callback(group.rmdir)
        (own / "cpu.shares").write_text("1024")
        (other / "cpu.shares").write_text(str(shares))
        (own / "cgroup.procs").write_text(str(os.getpid()))
        undo.callback((back / "cgroup.procs").write_text, str(os.getpid()))
        yield other


def _cpu_cgroup_of(pid: int) -> str:
    """The cgroup v1 `cpu` controller's path of `pid` ("/" at the root)."""
    for line in Path(f"/proc/{pid}/cgroup").read_text().splitlines():
        _, controllers, path = line.split(":", 2)
        if "cpu" in controllers.split(","):
            return path
    return "/"


def cgroups_usable() -> bool:
    """Whether the cgroup v1 cpu controller is mounted and this process may make groups
    there (tried: a group made and removed)."""
    if not (CPU_CGROUP / "cpu.shares").exists():
        return False
    probe = CPU_CGROUP / f"dual-aeb-idle-wakeup-{os.getpid()}-probe"
    try:
        probe.mkdir()
        probe.rmdir()
    except OSError:
        return False
    return True


def _arm(name: str, period_s: float, work_s: float, wakes: int) -> np.ndarray | None:
    """The lateness of `wakes` wake-ups with arm `name` set up; None where it cannot be."""
    with contextlib.ExitStack() as stack:
        if name in _SHARES:
            if not cgroups_usable():
                return None
            try:
                group = stack.enter_context(_cgroups(_SHARES[name]))
            except OSError:  # (a group it may make but not join or weigh)
                return None
            spinners = _spinners(new_session=False)
            stack.callback(_stop, spinners)
            for spinner in spinners:
                (group / "cgroup.procs").write_text(str(spinner.pid))
        elif name in _SLICES:
            if _SLICES[name]:
                if not custom_slices() or not set_slice(_SLICES[name]):
                    return None
                stack.callback(set_slice, 0.0)
            spinners = _spinners(new_session=False, idle=False)
            stack.callback(_stop, spinners)
        elif name != ARMS[0]:
            own = name != "spinners in this session"
            spinners = _spinners(new_session=own, nice=_SESSIONS[name])
            stack.callback(_stop, spinners)
        time.sleep(0.5)  # the spinners are up and spinning
        return _lateness_ms(period_s, work_s, wakes)


def _stop(spinners: list[subprocess.Popen]) -> None:
    for spinner in spinners:
        spinner.kill()
        spinner.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.idle_wakeup",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--period-ms", type=float, default=5.0)
    parser.add_argument("--work-ms", type=float, default=1.0)
    parser.add_argument("--wakes", type=int, default=1500, help="wake-ups per arm and repeat")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    if not hasattr(os, "SCHED_IDLE"):
        parser.exit(1, "idle_wakeup: this system has no SCHED_IDLE\n")
    late: dict[str, list[np.ndarray]] = {name: [] for name in ARMS}
    for _ in range(args.repeats):
        for name in ARMS:
            found = _arm(name, args.period_ms / 1e3, args.work_ms / 1e3, args.wakes)
            if found is not None:
                late[name].append(found)
    print(f"Machine: {machine()}; a wake every {args.period_ms:g} ms, {args.work_ms:g} ms of "
          f"work each, {args.wakes} wakes x {args.repeats} repeats per arm\n")
    print("| CPUs held by | wake late p50 ms | p99 | p99.9 | max | wakes over 1 ms |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in ARMS:
        if not late[name]:
            print(f"| {name} | n/a | n/a | n/a | n/a | n/a |")
            continue
        ms = np.concatenate(late[name])
        p50, p99, p999 = np.percentile(ms, [50, 99, 99.9])
        print(f"| {name} | {p50:.3f} | {p99:.3f} | {p999:.3f} | {ms.max():.2f} | "
              f"{(ms > 1.0).mean():.1%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
