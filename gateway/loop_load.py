"""How busy the event loop's thread has been lately, as a fraction of one core.

    load = LoopLoad()           # created, and read, on the loop's thread
    if load.fraction() < 0.6:   # the loop has room: do the work here
        ...

The loop's own CPU time (`time.thread_time`) over wall time, each `window_s` folded into a
running mean (`smoothing` for the newest window). Reading it costs one clock read of each
kind; a reading inside the current window returns the mean so far.
"""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["LoopLoad"]


class LoopLoad:
    def __init__(self, *, window_s: float = 0.05, smoothing: float = 0.3,
                 wall: Callable[[], float] = time.perf_counter,
                 cpu: Callable[[], float] = time.thread_time) -> None:
        self._window_s = window_s
        self._smoothing = smoothing
        self._wall, self._cpu = wall, cpu
        self._since, self._cpu_since = wall(), cpu()
        self._mean = 0.0

    def fraction(self) -> float:
        """The running mean of the thread's CPU use over the recent windows, 0 to 1."""
        now = self._wall()
        elapsed = now - self._since
        if elapsed >= self._window_s:
            used = self._cpu()
            share = min(1.0, max(0.0, (used - self._cpu_since) / elapsed))
            # a long silence weighs as several idle windows
            weight = min(1.0, self._smoothing * elapsed / self._window_s)
            self._mean += weight * (share - self._mean)
            self._since, self._cpu_since = now, used
        return self._mean
