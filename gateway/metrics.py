"""The gateway's Prometheus metrics, on a registry of its own (one per app), with the
process's CPU, memory and file descriptors (`process_*`) and the Python build (`python_info`).

The labelled children the request path counts on are looked up once and kept
(`decision`, `fallback`, `rule_call`): `Counter.labels()` costs a lock and a few checks per
call, several per request. Per-replica metrics carry `upstream`, the replica's name
(`mllm-0`, `mllm-1`, ... in the order of `mllm_urls`); `dual_aeb_gateway_mllm_replica_info`
maps each name to its URL.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from proto import FallbackReason
from services.common.metrics import add_process_metrics

if TYPE_CHECKING:
    from .replicas import Replica

__all__ = ["REPLICA_OUTCOMES", "WAIT_OUTCOMES", "GatewayMetrics"]

REPLICA_OUTCOMES = ("ok", "timeout", "error", "unavailable", "busy")

WAIT_OUTCOMES = ("answered", "failed", "late", "skipped", "unneeded")
# [s] from a fast GPU's tens of milliseconds to the paper's Jetson Orin (3.87 s)
MLLM_BUCKETS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 10.0)

# [s] fine at the bottom: the rule path answers in about a millisecond
LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03,
                   0.04, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.5, 5.0)


class GatewayMetrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = add_process_metrics(registry or CollectorRegistry())
        r = self.registry
        self.latency = Histogram("dual_aeb_gateway_request_seconds",
                                 "time from receiving a /v1/decide request to its answer",
                                 buckets=LATENCY_BUCKETS, registry=r)
        self.decisions = Counter("dual_aeb_gateway_decisions_total",
                                 "decisions by final action and source", ["action", "source"],
                                 registry=r)
        self.fallbacks = Counter("dual_aeb_gateway_fallbacks_total",
                                 "decisions that fell back, by reason", ["reason"], registry=r)
        self.mllm_calls = Counter("dual_aeb_gateway_mllm_calls_total",
                                  "MLLM calls by outcome (ok, timeout, error, unavailable, "
                                  "busy), all replicas together, and calls not made "
                                  "(breaker_open: no replica available; saturated: the "
                                  "healthy ones full)",
                                  ["outcome"], registry=r)
        self.replica_calls = Counter("dual_aeb_gateway_mllm_replica_calls_total",
                                     "MLLM calls by replica and outcome (ok, timeout, error, "
                                     "unavailable, busy)", ["upstream", "outcome"], registry=r)
        self.mllm_waits = Counter("dual_aeb_gateway_mllm_waits_total",
                                  "requests with a running MLLM call to wait for, by what came "
                                  "of it: answered, failed, late (waited to the deadline), "
                                  "skipped (expected too late, or the latencies too spread "
                                  "to tell) or unneeded (its verdict would be stale, or none "
                                  "on its prompt could change the answer)", ["outcome"], registry=r)
        self.mllm_call_latency = Histogram("dual_aeb_gateway_mllm_call_seconds",
                                           "time from sending an MLLM call to its answer "
                                           "(answered calls), by replica", ["upstream"],
                                           buckets=MLLM_BUCKETS, registry=r)
        self.mllm_latency_estimate = Gauge("dual_aeb_gateway_mllm_latency_estimate_seconds",
                                           "the latency the gateway expects of a replica's "
                                           "MLLM call (NaN before any call ended)",
                                           ["upstream"], registry=r)
        self.mllm_latency_spread = Gauge("dual_aeb_gateway_mllm_latency_spread_seconds",
                                         "how far apart a replica's recent MLLM call "
                                         "latencies lie: a request waits for a call only "
                                         "within its budget of both", ["upstream"],
                                         registry=r)
        self.replica_inflight = Gauge("dual_aeb_gateway_mllm_replica_inflight",
                                      "MLLM calls in flight, by replica", ["upstream"],
                                      registry=r)
        self.replica_info = Gauge("dual_aeb_gateway_mllm_replica_info",
                                  "1 for each MLLM replica: its name and base URL",
                                  ["upstream", "url"], registry=r)
        self.rule_calls = Counter("dual_aeb_gateway_rule_calls_total",
                                  "rule decisions by where they came from: rule-service "
                                  "calls (ok, timeout, error, unavailable, rejected, "
                                  "breaker_open, no_time) or prepare workers (ok, timeout, "
                                  "error, busy, no_time, queued, shed: answered 503, in_loop)",
                                  ["outcome"], registry=r)
        self.over_budget = Counter("dual_aeb_gateway_over_budget_total",
                                   "answers that left after their budget (should stay 0)",
                                   registry=r)
        self.log_errors = Counter("dual_aeb_gateway_log_errors_total",
                                  "decisions the log could not take (answered all the same)",
                                  registry=r)
        self.breaker = Gauge("dual_aeb_gateway_breaker_state",
                             "circuit breaker state: 0 closed, 1 half-open, 2 open",
                             ["upstream"], registry=r)
        self.streams = Gauge("dual_aeb_gateway_streams", "streams held", registry=r)
        self.mllm_inflight = Gauge("dual_aeb_gateway_mllm_inflight",
                                   "MLLM calls in flight, all replicas together", registry=r)
        for outcome in (*REPLICA_OUTCOMES, "breaker_open", "saturated"):
            self.mllm_calls.labels(outcome)
        for outcome in WAIT_OUTCOMES:
            self.mllm_waits.labels(outcome)
        for reason in FallbackReason:
            self.fallbacks.labels(reason.value)
        self._children: dict[tuple[Any, ...], Any] = {}

    def decision(self, action: str, source: str) -> Any:
        """The `decisions` child for (action, source), kept after its first use."""
        return self._child(self.decisions, action, source)

    def fallback(self, reason: str) -> Any:
        return self._child(self.fallbacks, reason)

    def rule_call(self, outcome: str) -> Any:
        return self._child(self.rule_calls, outcome)

    def mllm_call(self, outcome: str) -> Any:
        return self._child(self.mllm_calls, outcome)

    def mllm_wait(self, outcome: str) -> Any:
        return self._child(self.mllm_waits, outcome)

    def replica_call(self, replica: str, outcome: str) -> Any:
        return self._child(self.replica_calls, replica, outcome)

    def mllm_call_seconds(self, replica: str) -> Any:
        return self._child(self.mllm_call_latency, replica)

    def watch_replica(self, replica: Replica) -> None:
        """The replica's gauges (breaker state, latency estimate and spread, calls in flight),
        read from it when scraped, its info line, and its call counters at 0."""
        name = replica.name
        self.breaker.labels(name).set_function(lambda: int(replica.breaker.state))
        self.mllm_latency_estimate.labels(name).set_function(
            lambda: math.nan if (t := replica.latency.typical()) is None else t)
        self.mllm_latency_spread.labels(name).set_function(replica.latency.spread)
        self.replica_inflight.labels(name).set_function(lambda: replica.inflight)
        self.replica_info.labels(name, replica.url or "").set(1)
        for outcome in REPLICA_OUTCOMES:
            self.replica_call(name, outcome)

    def _child(self, metric: Counter | Histogram, *labels: str) -> Any:
        key = (id(metric), *labels)
        child = self._children.get(key)
        if child is None:
            child = self._children[key] = metric.labels(*labels)
        return child
