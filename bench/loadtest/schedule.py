"""Streams and their intended send times: pure, seeded, open loop.

Each stream has its own schedule, drawn from a generator seeded by (seed, stream index), so
stream k sends at the same times whatever the number of streams (a sweep's counts share
their first streams' schedules) and two runs with one seed send at the same times.

- `fixed`: every 1/hz seconds from a phase offset drawn uniformly in [0, 1/hz), so the
  streams do not all fire in the same instant (a fleet's AD stacks are not synchronised).
- `poisson`: exponential gaps of mean 1/hz, the first gap included.
"""

from __future__ import annotations

import math
import secrets
from dataclasses import dataclass

import numpy as np

__all__ = ["ARRIVALS", "KINDS", "Stream", "hazard_flags", "make_streams", "new_run_id",
           "send_times"]

ARRIVALS = ("fixed", "poisson")
KINDS = ("hazard", "clear")  # closing on a stopped car / a clear road behind a lead car


@dataclass(frozen=True)
class Stream:
    index: int
    id: str  # the request's stream_id, unique to the run
    kind: str  # one of KINDS
    layout: int  # which scene layout of its kind it drives through
    phase_s: float  # [s] where in the layout's cycle the stream starts


def new_run_id() -> str:
    """A short id unique to one run: stream ids carry it, so no two runs share a stream
    (the gateway keeps per-stream state: frames, verdicts, call times)."""
    return secrets.token_hex(4)


def hazard_flags(n: int, share: float) -> list[bool]:
    """Which of streams 0..n-1 are hazard streams: stream k is one when ceil((k+1) share)
    > ceil(k share). The first ceil(n share) of any n are hazards, spread evenly (0, 3, 6,
    ... for a third), and a stream's kind does not depend on n."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share {share} is not in [0, 1]")
    return [math.ceil((k + 1) * share - 1e-9) > math.ceil(k * share - 1e-9) for k in range(n)]


def make_streams(n: int, run_id: str, *, hazard_share: float, layouts: int, cycle_s: float,
                 seed: int) -> list[Stream]:
    """Streams 0..n-1 with ids `lt-<run_id>-<k>`; the streams of each kind take that kind's
    `layouts` in turn, each at its own seeded phase in the cycle."""
    if layouts < 1:
        raise ValueError("layouts must be at least 1")
    streams, seen = [], {kind: 0 for kind in KINDS}
    for k, hazard in enumerate(hazard_flags(n, hazard_share)):
        kind = KINDS[0] if hazard else KINDS[1]
        rng = np.random.default_rng([seed, k, 1])
        streams.append(Stream(index=k, id=f"lt-{run_id}-{k}", kind=kind,
                              layout=seen[kind] % layouts,
                              phase_s=float(rng.uniform(0.0, cycle_s))))
        seen[kind] += 1
    return streams


def send_times(n: int, hz: float, duration_s: float, arrivals: str, seed: int
               ) -> list[np.ndarray]:
    """For each of n streams, its intended send times [s from the run's start], ascending,
    in [0, duration_s)."""
    if arrivals not in ARRIVALS:
        raise ValueError(f"arrivals {arrivals!r} is not one of {ARRIVALS}")
    if hz <= 0 or duration_s <= 0:
        raise ValueError("hz and duration_s must be positive")
    period = 1.0 / hz
    out = []
    for k in range(n):
        rng = np.random.default_rng([seed, k, 0])
        if arrivals == "fixed":
            offset = rng.uniform(0.0, period)
            times = offset + period * np.arange(math.ceil((duration_s - offset) / period))
        else:
            expected = int(duration_s * hz)
            gaps = rng.exponential(period, size=expected + 10 * int(math.sqrt(expected)) + 10)
            times = np.cumsum(gaps)
            while times[-1] < duration_s:  # rare: draw more
                times = np.concatenate([times, times[-1] + np.cumsum(
                    rng.exponential(period, size=expected + 10))])
        out.append(times[times < duration_s])
    return out
