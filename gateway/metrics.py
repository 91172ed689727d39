"""The gateway's Prometheus metrics, on a registry of its own (one per app)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["GatewayMetrics"]

# [s] fine at the bottom: the rule path answers in about a millisecond
LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03,
                   0.04, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.5, 5.0)


class GatewayMetrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry()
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
                                  "MLLM calls by outcome (ok, timeout, error, unavailable) and "
                                  "calls not made (breaker_open, saturated)", ["outcome"],
                                  registry=r)
        self.rule_calls = Counter("dual_aeb_gateway_rule_calls_total",
                                  "rule-service calls by outcome (ok, timeout, error, "
                                  "unavailable, breaker_open, no_time)", ["outcome"], registry=r)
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
        self.mllm_inflight = Gauge("dual_aeb_gateway_mllm_inflight", "MLLM calls in flight",
                                   registry=r)
        for outcome in ("ok", "timeout", "error", "unavailable", "breaker_open", "saturated"):
            self.mllm_calls.labels(outcome)
        for reason in ("mllm_timeout", "mllm_error", "mllm_unavailable",
                       "rule_service_unavailable"):
            self.fallbacks.labels(reason)
