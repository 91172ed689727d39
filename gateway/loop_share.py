"""How much of its recent time the gateway's event loop has spent preparing bodies itself
(with prepare workers, `gateway.service.DecideService.decide_body`): past a share of it,
bodies wait at the workers instead, so that the loop's own preparing cannot hold back every
other answer (docs/gateway.md, step 1).

    share = LoopShare(0.25)
    share.spent(seconds, now)   # after each body the loop prepared
    if share.over(now): ...     # leave the next one to a worker
"""

from __future__ import annotations

import math

__all__ = ["LOOP_SHARE_WINDOW_S", "LoopShare"]

LOOP_SHARE_WINDOW_S = 0.25  # [s] about how far back LoopShare looks


class LoopShare:
    """The share of its time the event loop has spent preparing bodies itself, over about the
    last `window_s` (time decays it exponentially): `spent(seconds, now)`, then `over(now)`.
    Pure: the caller gives the times (its clock)."""

    def __init__(self, limit: float, *, window_s: float = LOOP_SHARE_WINDOW_S) -> None:
        self.limit, self._window_s = limit, window_s
        self._busy_s, self._at = 0.0, 0.0  # decayed seconds preparing, as of `_at`

    def _decayed(self, now: float) -> float:
        return self._busy_s * math.exp(-max(0.0, now - self._at) / self._window_s)

    def spent(self, seconds: float, now: float) -> None:
        self._busy_s, self._at = self._decayed(now) + seconds, now

    def share(self, now: float) -> float:
        return self._decayed(now) / self._window_s

    def over(self, now: float) -> bool:
        return self.share(now) >= self.limit
