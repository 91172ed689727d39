"""The knee of a sweep: the most streams the stack held within its budget. Pure.

A stream count holds when, over all its streams, p99 latency is within the budget, no
answer came later than budget + `LATE_SLACK_MS`, and every request got a decision. The knee
is the largest count that holds with every smaller count of the sweep holding too: the
load just before the first one that broke (a count that holds again above a broken one is
listed in `held` but is not the knee). None when the smallest count already broke.
"""

from __future__ import annotations

from .stats import LATE_SLACK_MS

__all__ = ["find_knee", "holds"]


def holds(point: dict, budget_ms: float) -> bool:
    """`point`: one sweep run's summary of all streams (`RunStats.summary()["all"]`)."""
    p99 = point["latency_ms"]["p99"]
    return (p99 is not None and p99 <= budget_ms and point["late"] == 0
            and not point["errors"])


def find_knee(points: dict[int, dict], budget_ms: float) -> dict:
    """`points`: stream count -> its summary of all streams."""
    held = [n for n in sorted(points) if holds(points[n], budget_ms)]
    knee = None
    for n in sorted(points):
        if n not in held:
            break
        knee = n
    return {"streams": knee, "held": held,
            "criterion": f"p99 <= {budget_ms:g} ms, no answer later than budget + "
                         f"{LATE_SLACK_MS:g} ms, no request without a decision"}
