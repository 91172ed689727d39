"""Configuration of the gateway: one settings object, every knob with its unit and reason.

Every field is reachable three ways, later ones winning: its default below, the environment
(`DUAL_AEB_GATEWAY_<FIELD>`, e.g. `DUAL_AEB_GATEWAY_BUDGET_MS=40`) and a CLI flag of
`dual-aeb serve gateway` (`--budget-ms 40`). Unknown keys are refused.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from proto import Mode

from .arbitration import ArbitrationConfig, signal_problem

__all__ = ["GatewaySettings"]

_A = ArbitrationConfig.model_fields


class GatewaySettings(BaseSettings):
    """Knobs of the decide path, the MLLM policy, the arbitration, resilience and the log."""

    model_config = SettingsConfigDict(env_prefix="DUAL_AEB_GATEWAY_", extra="forbid",
                                      frozen=True)

    host: str = Field("127.0.0.1", description="bind address (0.0.0.0 in a container)")
    port: int = Field(8100, ge=0, le=65535, description="the contract's gateway port")

    # upstreams
    rule_url: str = Field("http://127.0.0.1:8101", description="rule service base URL")
    mllm_url: str | None = Field("http://127.0.0.1:8102",
                                 description="MLLM service base URL; empty: rule path only")
    rule_client: Literal["fast", "httpx"] = Field(
        "fast", description="fast: the minimal keep-alive HTTP/1.1 client (gateway.http11, "
        "about 1 ms cheaper per call here); httpx: httpx.AsyncClient (also https)")

    # the budget
    budget_ms: float = Field(50.0, gt=0, le=60_000,
                             description="[ms] default answer budget: a 20 Hz control loop "
                             "leaves 50 ms per cycle")
    margin_ms: float = Field(5.0, ge=0,
                             description="[ms] kept back from the budget for arbitration, the "
                             "decision log, writing the answer and event-loop lag (measured "
                             "up to ~3 ms with 4 concurrent clients on 2 cores)")
    rule_timeout_ms: float = Field(20.0, gt=0,
                                   description="[ms] most a rule-service call may take; the "
                                   "service answers in about 1 ms, so 20 ms means it is sick")
    local_rule_reserve_ms: float = Field(5.0, ge=0,
                                         description="[ms] kept back for the in-process rule "
                                         "decision if the rule service fails (256 agents)")

    # when to ask the MLLM (times on the stream clock: the requests' timestamps)
    mllm_interval_s: float = Field(2.5, gt=0,
                                   description="[s] ask the MLLM at least this often while the "
                                   "rules say normal: the paper's trigger interval")
    mllm_mode: Mode = Field(Mode.DECISION,
                            description="full, decision or signal: the paper's Dual-AEB-S "
                            "(decision only) is 2.3x faster than full on an A100")
    mllm_deadline_ms: float = Field(4000.0, gt=0, le=600_000,
                                    description="[ms] a background MLLM call's own deadline: "
                                    "the paper's decision-only latency on Jetson Orin is 3.87 s")
    mllm_latency_window: int = Field(16, ge=1, le=1024,
                                     description="MLLM calls (answered, or timed out) the "
                                     "latency estimate looks back over: a few trigger "
                                     "intervals of a handful of streams")
    mllm_latency_quantile: float = Field(0.9, gt=0, le=1,
                                         description="the latency estimate is this quantile of "
                                         "that window: a request waits for a call only when "
                                         "it can plausibly answer within its budget")
    mllm_fresh_s: float = _A["mllm_fresh_s"]
    window_frames: int = Field(5, ge=1, le=32,
                               description="frames per MLLM window: the paper's Bench2Drive "
                               "windows hold 5")
    window_span_s: float = Field(1.6, ge=0,
                                 description="[s] oldest to newest frame of a window: the "
                                 "paper's range(cur-19, cur+1, 4) at 10 Hz")

    # arbitration (fields shared with gateway.arbitration.ArbitrationConfig)
    hard_brake_floor_s: float = _A["hard_brake_floor_s"]
    allow_escalation: bool = _A["allow_escalation"]
    allow_deescalation: bool = _A["allow_deescalation"]
    deescalate_unseen: bool = _A["deescalate_unseen"]
    rule_signal_normal: float = _A["rule_signal_normal"]
    rule_signal_warning: float = _A["rule_signal_warning"]
    rule_signal_emergency: float = _A["rule_signal_emergency"]
    brake_threshold: float = _A["brake_threshold"]

    # resilience
    breaker_failures: int = Field(3, ge=1, description="consecutive failures that open a "
                                  "breaker")
    breaker_reset_s: float = Field(5.0, gt=0, description="[s] an open breaker waits this long "
                                   "before letting one probe through (half-open)")
    mllm_max_inflight: int = Field(8, ge=1, description="MLLM calls in flight, all streams "
                                   "together; beyond that no call is sent (mllm_saturated), "
                                   "none is queued")
    rule_max_connections: int = Field(32, ge=1, description="pooled connections to the rule "
                                      "service")
    max_streams: int = Field(64, ge=1, description="streams kept (least recently used "
                             "evicted first); frames held: at most max_streams x "
                             "(window_frames + 1)")
    stream_idle_s: float = Field(60.0, gt=0, description="[s] a stream silent this long (wall "
                                 "clock) is forgotten")
    max_concurrency: int = Field(256, ge=1, description="requests handled at once; beyond "
                                 "that uvicorn answers 503 at once instead of queueing")
    max_body_bytes: int = Field(4_000_000, ge=1024, description="[bytes] a /v1/decide body: "
                                "one 2 MB base64 frame plus a full scene")

    # decision log
    log_path: Path | None = Field(Path("decisions.jsonl"),
                                  description="JSON-lines decision log; empty: no log")
    log_flush_ms: float = Field(100.0, gt=0, le=1000,
                                description="[ms] fsync the log at least this often")
    log_max_bytes: int = Field(64_000_000, ge=4096,
                               description="[bytes] rotate the log past this size")
    log_backups: int = Field(5, ge=0, description="rotated files kept (decisions.jsonl.1, ...)")

    log_level: Literal["debug", "info", "warning", "error"] = Field(
        "warning", description="uvicorn's log level")

    @model_validator(mode="after")
    def _coherent(self) -> GatewaySettings:
        if self.margin_ms >= self.budget_ms:
            raise ValueError(f"margin_ms ({self.margin_ms}) must be below budget_ms "
                             f"({self.budget_ms})")
        problem = signal_problem(self.rule_signal_normal, self.rule_signal_warning,
                                 self.rule_signal_emergency, self.brake_threshold)
        if problem:
            raise ValueError(problem)
        return self

    @field_validator("mllm_url", "log_path", mode="before")
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        return None if value == "" else value

    @property
    def arbitration(self) -> ArbitrationConfig:
        """The arbitration's part of these settings."""
        return ArbitrationConfig(**self.model_dump(include=set(_A)))

    @property
    def window_spacing_s(self) -> float:
        """[s] spacing of the frames kept for the MLLM window."""
        return self.window_span_s / max(1, self.window_frames - 1)
