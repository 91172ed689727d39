"""How long the MLLM takes, and whether a request should wait for a call. Pure, no I/O.

    estimate = LatencyEstimate(window=16, quantile=0.9)
    estimate.answered(0.012)                 # a call that answered after 12 ms
    estimate.unanswered(4.25)                # a call that ended unanswered after 4.25 s
    due_in = expected_in(estimate.typical(), age_s=0.0, oldest_out_s=0.03)
    wait = worth_waiting(estimate, age_s=0.0, oldest_out_s=0.03, left_s=time_to_deadline)

Why: a request waits for an MLLM call only when the call can plausibly answer within the
request's budget; otherwise waiting costs the rule's decision its time and gains nothing.
The evidence is the gateway's own calls, measured on its clock from sending to answer (so
the MLLM's queueing and batching are in them):

- `typical`: the `quantile` of the last `window` calls' latencies, the floor(q n)-th smallest
  of n (at least the smallest): answered calls, and calls that ended unanswered at their own
  deadline, entered with the time they ran (at least that long). None before any call ended.
  Rounding down, one slow outlier among the first few calls (a cold connection, the model's
  first run) stops counting once a second call is in.
- `spread`: how far apart the window's latencies lie: the `quantile` less the latency at the
  same rank from the other end (0 while those ranks meet: the first few calls).
- A call still out for `b` seconds has not answered in `b`: the MLLM takes at least that now.

`expected_in` turns these into the time from now until a call of a given age answers: on
schedule (younger than typical), the rest of the typical latency; overdue, or nothing
measured yet, as long again as it has run (so a new call with nothing known is waited for,
and a call that outlived one request's wait is not waited for by the next); never sooner
than the oldest call still out says. `worth_waiting` waits when that is within the time left
and the spread is too: an MLLM that batches answers a call when the batch it fell into ends,
so its latencies spread over a batch's compute, and a call near the typical latency is then
as likely to land a batch later as within the budget; with latencies that close together (a
steady device, a fast MLLM) the expectation holds.
"""

from __future__ import annotations

import math
from collections import deque

__all__ = ["LatencyEstimate", "expected_in", "worth_waiting"]


class LatencyEstimate:
    """The recent latencies of the MLLM's calls: their high quantile and their spread."""

    def __init__(self, *, window: int = 16, quantile: float = 0.9) -> None:
        if window < 1 or not 0 < quantile <= 1:
            raise ValueError("window must be >= 1 and 0 < quantile <= 1")
        self._samples: deque[float] = deque(maxlen=window)
        self._quantile = quantile
        self._typical: float | None = None
        self._spread = 0.0

    def __len__(self) -> int:
        return len(self._samples)

    def answered(self, latency_s: float) -> None:
        """A call that answered after `latency_s` [s]."""
        self._add(latency_s)

    def unanswered(self, elapsed_s: float) -> None:
        """A call that ended without an answer (its own deadline) after `elapsed_s` [s]: the
        MLLM took at least that long."""
        self._add(elapsed_s)

    def _add(self, seconds: float) -> None:
        self._samples.append(max(0.0, seconds))
        ordered = sorted(self._samples)
        rank = max(0, math.floor(self._quantile * len(ordered)) - 1)
        mirror = len(ordered) - 1 - rank  # the same rank from the other end
        self._typical = ordered[rank]
        self._spread = ordered[max(rank, mirror)] - ordered[min(rank, mirror)]

    def typical(self) -> float | None:
        """[s] the `quantile` of the window's latencies (rounded down to a sample); None
        before any call ended."""
        return self._typical

    def spread(self) -> float:
        """[s] between the `quantile` of the window's latencies and the latency at the same
        rank from the other end; 0 while the two ranks meet."""
        return self._spread


def expected_in(typical_s: float | None, *, age_s: float, oldest_out_s: float = 0.0) -> float:
    """[s] from now until a call that has run `age_s` (0: one sent now) is expected to answer,
    given the typical latency (`LatencyEstimate.typical`) and how long the oldest call still
    out has run (`oldest_out_s`, this one included)."""
    if typical_s is not None and age_s < typical_s:
        due = typical_s - age_s  # on schedule
    else:
        due = age_s  # overdue, or nothing measured: as long again as it has run
    return max(due, oldest_out_s - age_s, 0.0)


def worth_waiting(estimate: LatencyEstimate, *, age_s: float, oldest_out_s: float,
                  left_s: float) -> bool:
    """Whether a request with `left_s` [s] to its deadline should wait for a call that has
    run `age_s`: when the call is expected sooner (`expected_in`) and the estimate's
    latencies spread no wider than that time, so that the expectation can be trusted."""
    return (expected_in(estimate.typical(), age_s=age_s, oldest_out_s=oldest_out_s) < left_s
            and estimate.spread() <= left_s)
