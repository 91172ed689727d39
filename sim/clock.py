"""Simulated time for asyncio code: a clock and an event loop that jumps instead of waiting.

    clock = SimClock()
    loop = SimLoop(clock)
    loop.run_until_idle(1.5)                    # every timer due by t = 1.5 s has run
    loop.run_until_complete(coro)               # its sleeps and timeouts take no wall time

`loop.time()` is `clock()`, so `asyncio.sleep`, `asyncio.wait(timeout=...)` and
`asyncio.timeout` count simulated seconds, and code given the same clock (the gateway's
`DecideService(clock=...)`) measures its deadlines in the same seconds. Where a real loop
would block until its next timer, this one moves the clock to that timer at once: a wait
resolves instantly in wall time and exactly in simulated time, whatever the CPU. Compute
between awaits takes no simulated time. The clock never goes backwards.

Only for code that does no real I/O (the loop polls its selector without blocking, and a
loop with nothing scheduled while a result is awaited is a deadlock, raised as such).
"""

from __future__ import annotations

import asyncio
import math
import selectors

__all__ = ["SimClock", "SimLoop"]


class SimClock:
    """Simulated seconds; `clock()` reads them. Moved only by its `SimLoop`."""

    __slots__ = ("now",)

    def __init__(self, start: float = 0.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now


class _JumpSelector(selectors.DefaultSelector):
    """Polls without blocking; where the loop would wait `timeout`, moves the clock instead
    (never past the loop's horizon: there it stops the loop)."""

    def __init__(self, clock: SimClock) -> None:
        super().__init__()
        self.clock = clock
        self.horizon = math.inf
        self.loop: SimLoop | None = None

    def select(self, timeout: float | None = None) -> list:
        events = super().select(0)
        if events or timeout == 0:
            return events
        target = math.inf if timeout is None else self.clock.now + timeout
        if target > self.horizon:  # everything due by the horizon has run
            self.clock.now = max(self.clock.now, self.horizon)
            assert self.loop is not None
            self.loop.stop()
        elif timeout is None:
            raise RuntimeError("simulated loop: nothing scheduled, yet a result is awaited")
        else:
            self.clock.now = target
        return events


class SimLoop(asyncio.SelectorEventLoop):
    """An event loop on a `SimClock`."""

    def __init__(self, clock: SimClock) -> None:
        self._jump = _JumpSelector(clock)
        super().__init__(self._jump)
        self._jump.loop = self
        self.clock = clock

    def time(self) -> float:
        return self.clock.now

    def run_until_idle(self, horizon: float) -> None:
        """Move the clock to `horizon` [s] (if it is not already past it), running every
        callback due by then, in time order, until none is left."""
        self._jump.horizon = horizon
        try:
            self.run_forever()
        finally:
            self._jump.horizon = math.inf
