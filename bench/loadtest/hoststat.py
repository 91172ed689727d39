"""The whole machine's CPU during a run, from Linux's /proc/stat, beside the late answers.

On a virtual machine the hypervisor can take a vCPU away for tens of milliseconds (*steal*
time, which the guest's own accounting cannot avoid), and a deployment judged on its tail
must tell such a spell from its own overload. Every `Watcher` round reads the `cpu` line
(`parse_cpu_line`); `host_summary` turns the samples into busy cores and the steal share per
interval, and places each late answer (by its intended send time) in its interval, so that
a report says whether the late answers fell where the machine was being stolen from.

Pure but for `read` and `calibrate`. An embedded box (no hypervisor) shows a steal share of
0. A shared VM's speed also drifts without any steal (the same requests cost the gateway up
to a third more CPU hour to hour here, a neighbour's load on the same cores), so each count
begins with `calibrate`: the time of a fixed pure-Python loop, comparable between runs on
one machine.
"""

from __future__ import annotations

import bisect
import itertools
import os
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

__all__ = ["CALIBRATION_LOOP", "HostSample", "calibrate", "host_summary", "parse_cpu_line",
           "read"]

PROC_STAT = Path("/proc/stat")
# the `cpu` line's columns (proc(5)); guest time is already inside user and nice
_USER, _NICE, _SYSTEM, _IDLE, _IOWAIT, _IRQ, _SOFTIRQ, _STEAL = range(8)
_BUSY = (_USER, _NICE, _SYSTEM, _IRQ, _SOFTIRQ)


class HostSample(NamedTuple):
    """The machine's cumulative CPU time, all CPUs together, at one instant [clock ticks]."""

    at: float  # [s] on the client loop's clock
    busy: int  # user, nice, system, irq, softirq
    steal: int  # taken by the hypervisor while this machine had work
    total: int  # busy, steal, idle, iowait


def parse_cpu_line(line: str, at: float) -> HostSample:
    """The aggregate `cpu` line of /proc/stat (at least the eight columns up to steal)."""
    name, *fields = line.split()
    if name != "cpu" or len(fields) < _STEAL + 1:
        raise ValueError(f"not /proc/stat's cpu line: {line!r}")
    ticks = [int(value) for value in fields[:_STEAL + 1]]
    return HostSample(at, sum(ticks[i] for i in _BUSY), ticks[_STEAL], sum(ticks))


def read(at: float) -> HostSample | None:
    """This machine now, or None where there is no /proc/stat (not Linux)."""
    try:
        with PROC_STAT.open() as stat:
            return parse_cpu_line(stat.readline(), at)
    except (OSError, ValueError):
        return None


def _share(part: int, whole: int) -> float:
    return part / whole if whole > 0 else 0.0


class _Interval(NamedTuple):
    start: float  # [s] from the first sample
    length: float  # [s]
    busy_cores: float
    steal: int  # [ticks]
    total: int  # [ticks]
    late: int  # late answers whose intended send time falls in it

    def row(self) -> dict:
        return {"t": round(self.start, 3), "s": round(self.length, 3),
                "busy_cores": round(self.busy_cores, 3),
                "steal_share": round(_share(self.steal, self.total), 4), "late": self.late}


def _steal_share(intervals: list[_Interval]) -> float | None:
    if not intervals:
        return None
    return round(_share(sum(i.steal for i in intervals), sum(i.total for i in intervals)), 4)


CALIBRATION_LOOP = 1_000_000  # the integers `calibrate` sums


def calibrate(rounds: int = 7) -> float:
    """[ms] the median over `rounds` of `sum(range(CALIBRATION_LOOP))` in this process: the
    machine's speed now (lower is faster), for telling a slow spell from slow code."""
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        sum(range(CALIBRATION_LOOP))
        times.append((time.perf_counter() - start) * 1e3)
    return round(statistics.median(times), 2)


def host_summary(samples: Sequence[HostSample], late_at: Sequence[float],
                 ticks_per_s: float | None = None) -> dict | None:
    """Busy cores and steal share over the run and per interval between samples, and the late
    answers (`late_at`: their intended send times, on the samples' clock) by interval: how many
    fell in intervals with any steal, and the steal share of the intervals holding late answers
    against that of the others. None with fewer than two samples."""
    if len(samples) < 2:
        return None
    hz = ticks_per_s or os.sysconf("SC_CLK_TCK")
    late = sorted(late_at)

    def late_before(t: float) -> int:
        return bisect.bisect_left(late, t)

    first, last = samples[0], samples[-1]
    intervals = [_Interval(a.at - first.at, b.at - a.at,
                           (b.busy - a.busy) / hz / max(b.at - a.at, 1e-9),
                           b.steal - a.steal, b.total - a.total,
                           late_before(b.at) - late_before(a.at))
                 for a, b in itertools.pairwise(samples)]
    with_late = [i for i in intervals if i.late]
    timeline = [i.row() for i in intervals]
    return {
        "intervals": len(intervals),
        "busy_cores": round((last.busy - first.busy) / hz / max(last.at - first.at, 1e-9), 3),
        "steal_share": round(_share(last.steal - first.steal, last.total - first.total), 4),
        "steal_share_max": max(row["steal_share"] for row in timeline),
        "late": len(late),
        "late_outside": len(late) - (late_before(last.at) - late_before(first.at)),
        "late_intervals": len(with_late),
        "late_in_stolen_intervals": sum(i.late for i in intervals if i.steal > 0),
        "steal_share_late_intervals": _steal_share(with_late),
        "steal_share_other_intervals": _steal_share([i for i in intervals if not i.late]),
        "timeline": timeline,
    }
