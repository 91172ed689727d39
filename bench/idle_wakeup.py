"""How late a quick thread wakes where a SCHED_IDLE process holds every CPU, by session.

    python -m bench.idle_wakeup [--period-ms 5] [--work-ms 1] [--wakes 1500] [--repeats 2]

This thread sleeps to a fixed schedule (every `--period-ms`), works `--work-ms` in Python
at each wake, and records how late each wake came: with the CPUs otherwise idle; with one
SCHED_IDLE spinner per CPU in this process's session; and with the same spinners in a
session of their own, as a separately started MLLM would be. Linux preempts a SCHED_IDLE
thread at once for a woken normal one of its own scheduling group (a session, under
autogroup); across groups it weighs the groups, and the woken thread waits for the next
scheduler tick. That is why `dual-aeb up`, the load test's stack and the gateway's prepare
workers keep one session (`services/common/cpu.py`). Arms alternate within each repeat, so
a drift of the machine's speed reaches every row alike.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

from bench.prepare_gaps import spin
from bench.rule_latency import machine

__all__ = ["ARMS", "main"]

ARMS = ("no spinner", "spinners in this session", "spinners in a session of their own")

_SPIN = ("import os\n"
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


def _arm(name: str, period_s: float, work_s: float, wakes: int) -> np.ndarray:
    spinners = [] if name == ARMS[0] else [
        subprocess.Popen([sys.executable, "-c", _SPIN], start_new_session=name == ARMS[2])
        for _ in range(os.cpu_count() or 1)]
    try:
        time.sleep(0.5)  # the spinners are up and spinning
        return _lateness_ms(period_s, work_s, wakes)
    finally:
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
            late[name].append(_arm(name, args.period_ms / 1e3, args.work_ms / 1e3, args.wakes))
    print(f"Machine: {machine()}; a wake every {args.period_ms:g} ms, {args.work_ms:g} ms of "
          f"work each, {args.wakes} wakes x {args.repeats} repeats per arm\n")
    print("| CPUs held by | wake late p50 ms | p99 | p99.9 | max | wakes over 1 ms |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in ARMS:
        ms = np.concatenate(late[name])
        p50, p99, p999 = np.percentile(ms, [50, 99, 99.9])
        print(f"| {name} | {p50:.3f} | {p99:.3f} | {p999:.3f} | {ms.max():.2f} | "
              f"{(ms > 1.0).mean():.1%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
