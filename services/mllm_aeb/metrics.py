"""Prometheus metrics of the MLLM service, on a registry of its own (one per app), with the
process's CPU and memory (`services.common.metrics.add_process_metrics`)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from services.common.metrics import add_process_metrics

__all__ = ["MLLMMetrics", "Outcome"]

Outcome = str  # ok | invalid | deadline | queue_full | disconnected | not_ready | error

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class MLLMMetrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = add_process_metrics(registry if registry is not None
                                            else CollectorRegistry())
        self.queue_seconds = Histogram(
            "dual_aeb_mllm_queue_seconds", "time from receipt to the start of the batch's "
            "compute", ["mode"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.compute_seconds = Histogram(
            "dual_aeb_mllm_compute_seconds", "model time of the batch a request rode in",
            ["mode"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.batch_size = Histogram(
            "dual_aeb_mllm_batch_size", "requests per model batch", ["mode"],
            buckets=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64), registry=self.registry)
        self.requests = Counter(
            "dual_aeb_mllm_requests", "requests by mode and outcome", ["mode", "outcome"],
            registry=self.registry)
        self.queue_depth = Gauge("dual_aeb_mllm_queue_depth", "requests waiting for a batch",
                                 registry=self.registry)

    def outcome(self, mode: str, outcome: Outcome) -> None:
        self.requests.labels(mode=mode, outcome=outcome).inc()
