"""Latency and answer counts of one load run, per stream kind (and latency per stream): pure.

Latency is from each request's *intended* send time to its answer, recorded in an
HdrHistogram (`Latency`), so a client that is late
sending, or a server that stalls a whole stream, shows in the tail instead of hiding it
(no coordinated omission). Answers are counted by whatever `source` and `fallback_reason`
the gateway returns (no enum is assumed), requests that got no decision by their error.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LATE_SLACK_MS", "PERCENTILES", "KindStats", "Latency", "RunStats",
           "stream_tails"]

LATE_SLACK_MS = 10.0  # [ms] an answer later than budget + this is "late": the goal is none
PERCENTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p99_9", 99.9))
_LOWEST_US, _HIGHEST_US = 1, 3_600_000_000


class Latency:
    """An HdrHistogram of latencies (us, 3 significant digits, 1 us to 1 h) and their sum
    (hdrh's own mean walks every bucket in Python: 0.2 s a call). Values are kept as they
    come and go into the histogram when it is first read after them: hdrh records in Python,
    about 12 us a value, which the client would otherwise spend between its sends."""

    def __init__(self) -> None:
        from hdrh.histogram import HdrHistogram

        self._histogram = HdrHistogram(_LOWEST_US, _HIGHEST_US, 3)
        self._pending: list[int] = []  # [us] values not yet in the histogram
        self.total_s = 0.0

    def record(self, seconds: float) -> None:
        self._pending.append(min(_HIGHEST_US, max(_LOWEST_US, round(seconds * 1e6))))
        self.total_s += seconds

    @property
    def histogram(self):
        """The `hdrh.histogram.HdrHistogram` of every value recorded so far."""
        if self._pending:
            record = self._histogram.record_value
            for value in self._pending:
                record(value)
            self._pending.clear()
        return self._histogram

    @property
    def count(self) -> int:
        return self.histogram.get_total_count()

    def percentile_ms(self, q: float) -> float:
        return self.histogram.get_value_at_percentile(q) / 1e3

    @property
    def max_ms(self) -> float:
        return self.histogram.get_max_value() / 1e3

    def summary(self) -> dict:
        """count, p50, p90, p99, p99.9, max and mean in ms (None when empty)."""
        count = self.count
        out: dict = {"count": count}
        for name, q in PERCENTILES:
            out[name] = round(self.percentile_ms(q), 3) if count else None
        out["max"] = round(self.max_ms, 3) if count else None
        out["mean"] = round(self.total_s * 1e3 / count, 3) if count else None
        return out


@dataclass
class KindStats:
    """One stream kind's answers (or all streams': kind "all")."""

    latency: Latency = field(default_factory=Latency)
    send_lag: Latency = field(default_factory=Latency)
    gateway: Latency = field(default_factory=Latency)  # its own time: `timings_ms.total`
    over_budget: int = 0
    late: int = 0
    sources: Counter = field(default_factory=Counter)
    fallback_reasons: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)
    models: Counter = field(default_factory=Counter)

    def summary(self) -> dict:
        return {"latency_ms": self.latency.summary(),
                "send_lag_ms": self.send_lag.summary(),
                "gateway_ms": self.gateway.summary(),
                "over_budget": self.over_budget, "late": self.late,
                "sources": dict(self.sources.most_common()),
                "fallback_reasons": dict(self.fallback_reasons.most_common()),
                "errors": dict(self.errors.most_common()),
                "mllm_models": dict(self.models.most_common())}


class RunStats:
    """Every request of one run, by stream kind and in all (`"all"`)."""

    def __init__(self, budget_ms: float, kinds: tuple[str, ...]) -> None:
        self.budget_ms = budget_ms
        self.kinds = {kind: KindStats() for kind in (*kinds, "all")}
        self.late_at: list[float] = []  # the late answers' intended send times, as given
        self.by_stream: dict[str, list[float]] = {}  # stream id -> its answers' latencies [s]

    def answer(self, kind: str, latency_s: float, send_lag_s: float, source: str,
               fallback_reason: str | None, model: str | None, *,
               intended: float | None = None, stream: str | None = None,
               gateway_s: float | None = None) -> None:
        """A decision that came back, `latency_s` after its intended send time (`intended`,
        on the client's clock: kept for a late answer, to place it in time), for `stream`
        (its id: each stream's own tail, `stream_tails`); `gateway_s`: the part the gateway
        timed itself, from its receipt to its answer (`timings_ms.total`), when it said."""
        if stream is not None:
            self.by_stream.setdefault(stream, []).append(latency_s)
        over = latency_s * 1e3 > self.budget_ms
        late = latency_s * 1e3 > self.budget_ms + LATE_SLACK_MS
        if late and intended is not None:
            self.late_at.append(intended)
        for stats in (self.kinds[kind], self.kinds["all"]):
            stats.latency.record(latency_s)
            stats.send_lag.record(send_lag_s)
            if gateway_s is not None:
                stats.gateway.record(gateway_s)
            stats.over_budget += over
            stats.late += late
            stats.sources[source] += 1
            stats.fallback_reasons[fallback_reason or "none"] += 1
            if model is not None:
                stats.models[model] += 1

    def failure(self, kind: str, error: str) -> None:
        """A request that got no decision: an HTTP status other than 200, a broken
        connection, or no answer within the client's timeout."""
        for stats in (self.kinds[kind], self.kinds["all"]):
            stats.errors[error] += 1

    def summary(self) -> dict:
        return {kind: stats.summary() for kind, stats in self.kinds.items()}


def stream_tails(latencies_s: dict[str, list[float]]) -> dict[str, dict]:
    """Per stream id: answers, p50, p99 and max [ms] of its latencies, nearest-rank
    percentiles (a stream has hundreds of answers, not a histogram's worth). A goal stated
    "for every stream" is read here: with fixed arrivals each stream keeps its phase in the
    period, and the streams whose phases cluster wait for each other every period."""
    out = {}
    for stream, values in latencies_s.items():
        ms = np.asarray(values) * 1e3
        p50, p99 = np.percentile(ms, (50.0, 99.0), method="inverted_cdf")
        out[stream] = {"answers": len(ms), "p50": round(float(p50), 3),
                       "p99": round(float(p99), 3), "max": round(float(ms.max()), 3)}
    return out
