"""CPU time and resident memory of a local process, from Linux's /proc.

Used where a service's `/metrics` carries no `process_cpu_seconds_total` /
`process_resident_memory_bytes` (the services' registries hold only their own metrics):
the process is the one listening on the service's local port (or one this tool started).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import NamedTuple

__all__ = ["ProcSample", "listening_pid", "sample"]

PROC = Path("/proc")
_LISTEN = "0A"  # TCP state LISTEN in /proc/net/tcp


class ProcSample(NamedTuple):
    """One process, with the processes it started, at one instant."""

    cpu_s: float  # user + system, all threads, of it and its descendants (exited ones too)
    rss_bytes: int  # of it and its live descendants


def sample(pid: int, *, children: bool = True) -> ProcSample | None:
    """User + system CPU seconds of `pid` (all its threads) and its RSS, each with those of
    its live descendants unless `children` is false (the gateway's prepare workers, a
    server's worker processes); None if `pid` is gone."""
    own = _own(pid, reaped=children)
    if own is None:
        return None
    cpu, rss = own
    for child in _descendants(pid) if children else ():
        got = _own(child, reaped=True)
        if got is not None:
            cpu, rss = cpu + got[0], rss + got[1]
    return ProcSample(cpu, rss)


def _own(pid: int, *, reaped: bool) -> tuple[float, int] | None:
    """(CPU s, RSS bytes) of `pid`; with `reaped`, its exited and collected children's CPU
    too (so that a worker that exits keeps counting)."""
    try:
        stat = (PROC / str(pid) / "stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    used = [11, 12, 13, 14] if reaped else [11, 12]  # utime, stime (cutime, cstime)
    cpu = sum(int(fields[i]) for i in used) / ticks
    return cpu, int(fields[21]) * os.sysconf("SC_PAGE_SIZE")


def _descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        parent = todo.pop()
        with contextlib.suppress(OSError):
            for task in (PROC / str(parent) / "task").iterdir():
                children = [int(c) for c in (task / "children").read_text().split()]
                found.extend(children)
                todo.extend(children)
    return found


def _listening_inodes(port: int) -> set[str]:
    inodes = set()
    for table in ("tcp", "tcp6"):
        with contextlib.suppress(OSError):
            for line in (PROC / "net" / table).read_text().splitlines()[1:]:
                cols = line.split()
                if len(cols) > 9 and cols[3] == _LISTEN and int(cols[1].rsplit(":", 1)[1],
                                                                16) == port:
                    inodes.add(cols[9])
    return inodes


def listening_pid(port: int) -> int | None:
    """The pid of the local process listening on TCP `port`, if this user may see it."""
    inodes = _listening_inodes(port)
    if not inodes:
        return None
    targets = {f"socket:[{inode}]" for inode in inodes}
    for entry in PROC.iterdir():
        if not entry.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            for fd in (entry / "fd").iterdir():
                with contextlib.suppress(OSError):
                    if os.readlink(fd) in targets:
                        return int(entry.name)
    return None
