"""The MLLM replicas behind the gateway, and which one takes the next call. Pure, no I/O.

    replicas = ReplicaSet([Replica("mllm-0", client, breaker, latency, url=...), ...],
                          max_inflight=8)
    replica, refusal = replicas.choose()       # (Replica, None) or (None, "saturated" | ...)
    replica.sent(key, at=now)                  # ... the call goes out ...
    replica.ended(key)

Each replica has its own circuit breaker (`gateway.breaker`) and its own latency estimate
(`gateway.latency`): one dead or slow box opens its own breaker and sets its own expected
latency, and the others go on. `choose` takes, among the replicas below `max_inflight` calls
in flight whose breaker lets a call through, the one with the fewest calls in flight; ties
go round robin (the first at or after the replica after the last one chosen), so the same
sequence of calls and answers always picks the same replicas. A breaker is asked
(`allow()`, which in half-open takes the one probe) only for the replica about to be chosen,
in that order: a replica whose breaker has just turned half-open holds no call, so the next
call is its probe. With none chosen the refusal says why: `saturated` when a replica with a
closed breaker was passed over only for being full, else `unavailable` (every breaker open,
or a probe already out).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from .breaker import BreakerState, CircuitBreaker
from .latency import LatencyEstimate

if TYPE_CHECKING:
    from .clients import MllmClient

__all__ = ["Refusal", "Replica", "ReplicaSet", "replica_name"]

Refusal = Literal["saturated", "unavailable"]


def replica_name(index: int) -> str:
    """The name of the `index`-th replica (0-based) in metrics and the decision log."""
    return f"mllm-{index}"


@dataclass(eq=False)
class Replica:
    """One MLLM service: its client, breaker, latency estimate and calls in flight."""

    name: str
    client: MllmClient
    breaker: CircuitBreaker
    latency: LatencyEstimate
    url: str | None = None
    out: dict[Hashable, float] = field(default_factory=dict)  # call -> when it was sent

    @property
    def inflight(self) -> int:
        return len(self.out)

    def sent(self, key: Hashable, *, at: float) -> None:
        self.out[key] = at

    def ended(self, key: Hashable) -> None:
        self.out.pop(key, None)

    def oldest_sent(self) -> float | None:
        """When the oldest call still out was sent (None: none out)."""
        return min(self.out.values(), default=None)


class ReplicaSet:
    """The replicas in their configured order, and the round-robin cursor of `choose`."""

    def __init__(self, replicas: Sequence[Replica], *, max_inflight: int) -> None:
        if max_inflight < 1:
            raise ValueError("max_inflight must be >= 1")
        if len({r.name for r in replicas}) != len(replicas):
            raise ValueError("replica names must be unique")
        self.replicas: tuple[Replica, ...] = tuple(replicas)
        self.max_inflight = max_inflight
        self._next = 0  # where ties start: the replica after the last one chosen

    def __len__(self) -> int:
        return len(self.replicas)

    def __iter__(self) -> Iterator[Replica]:
        return iter(self.replicas)

    def __getitem__(self, index: int) -> Replica:
        return self.replicas[index]

    @property
    def inflight(self) -> int:
        return sum(r.inflight for r in self.replicas)

    def choose(self) -> tuple[Replica, None] | tuple[None, Refusal]:
        """The replica for the next call (its breaker's `allow()` taken), or why none."""
        n = len(self.replicas)
        order = sorted(range(n), key=lambda i: (self.replicas[i].inflight, (i - self._next) % n))
        full_but_healthy = False
        for i in order:
            replica = self.replicas[i]
            if replica.inflight >= self.max_inflight:
                full_but_healthy |= replica.breaker.state is BreakerState.CLOSED
                continue
            if replica.breaker.allow():
                self._next = (i + 1) % n
                return replica, None
        return None, "saturated" if full_but_healthy else "unavailable"
