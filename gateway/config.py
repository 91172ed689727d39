"""Configuration of the gateway: one settings object, every knob with its unit and reason.

Every field is reachable three ways, later ones winning: its default below, the environment
(`DUAL_AEB_GATEWAY_<FIELD>`, e.g. `DUAL_AEB_GATEWAY_BUDGET_MS=40`) and a CLI flag of
`dual-aeb serve gateway` (`--budget-ms 40`). Unknown keys are refused.

The MLLM replicas, `mllm_urls`, are a list: the flag `--mllm-urls URL` (alias `--mllm-url`)
may be repeated, and the environment's `DUAL_AEB_GATEWAY_MLLM_URLS` (alias, from the days of
one replica: `DUAL_AEB_GATEWAY_MLLM_URL`) takes one URL, a comma-separated list or a JSON
list; `GatewaySettings(mllm_url=...)` is the same alias. An empty value means no MLLM.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from proto import Limits, Mode
from services.common.connections import ConnectionSettings

from .arbitration import ArbitrationConfig

__all__ = ["MLLM_URL_ALIAS", "GatewaySettings", "parse_url_list"]

_ARBITRATION_FIELDS = tuple(ArbitrationConfig.model_fields)
MLLM_URL_ALIAS = "mllm_url"  # the field's name while the gateway took one MLLM
_ENV_PREFIX = "DUAL_AEB_GATEWAY_"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")  # the Host values allowed by default


def parse_url_list(value: object) -> object:
    """Base URLs from a string (one URL, a comma-separated list, or a JSON list) or a
    sequence of such strings; empty items dropped, so "" and None are no URL at all. Other
    input is returned as given, for the field's own validation to name."""
    if value is None:
        return ()
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)):
        return value
    urls: list[str] = []
    for item in items:
        if not isinstance(item, str):
            return value
        text = item.strip()
        if text.startswith("["):
            try:
                parsed = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"not a JSON list of URLs: {exc}") from None
            if not isinstance(parsed, list) or not all(isinstance(u, str) for u in parsed):
                raise ValueError("a JSON value must be a list of URL strings")
            urls.extend(u.strip() for u in parsed)
        else:
            urls.extend(part.strip() for part in text.split(","))
    return tuple(url for url in urls if url)


class _FlatArbitrationEnv(PydanticBaseSettingsSource):
    """`DUAL_AEB_GATEWAY_<FIELD>` for the arbitration's fields (the names scripts use, e.g.
    `DUAL_AEB_GATEWAY_HARD_BRAKE_FLOOR_S`) as `arbitration.<field>`, below the nested
    `DUAL_AEB_GATEWAY_ARBITRATION__<FIELD>`."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        env = {k.upper(): v for k, v in os.environ.items()}
        found = {name: env[_ENV_PREFIX + name.upper()] for name in _ARBITRATION_FIELDS
                 if _ENV_PREFIX + name.upper() in env}
        return {"arbitration": found} if found else {}


class _SingleMllmUrlEnv(PydanticBaseSettingsSource):
    """`DUAL_AEB_GATEWAY_MLLM_URL`, the alias of `DUAL_AEB_GATEWAY_MLLM_URLS` (which wins
    over it; both set to different values is refused as ambiguous)."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        env = {k.upper(): v for k, v in os.environ.items()
               if k.upper().startswith(_ENV_PREFIX + "MLLM_URL")}
        single, listed = env.get(_ENV_PREFIX + "MLLM_URL"), env.get(_ENV_PREFIX + "MLLM_URLS")
        if single is None:
            return {}
        if listed is not None and parse_url_list(listed) != parse_url_list(single):
            raise ValueError(f"{_ENV_PREFIX}MLLM_URLS and its alias {_ENV_PREFIX}MLLM_URL "
                             "are both set, differently: set one")
        return {"mllm_urls": single}


class GatewaySettings(BaseSettings):
    """Knobs of the decide path, the MLLM policy, the arbitration, resilience and the log."""

    model_config = SettingsConfigDict(env_prefix="DUAL_AEB_GATEWAY_", extra="forbid",
                                      frozen=True, env_nested_delimiter="__")

    host: str = Field("127.0.0.1", description="bind address (0.0.0.0 in a container)")
    port: int = Field(8100, ge=0, le=65535, description="the contract's gateway port")

    # upstreams
    rule_url: str = Field("http://127.0.0.1:8101", description="rule service base URL")
    mllm_urls: Annotated[tuple[str, ...], NoDecode] = Field(
        ("http://127.0.0.1:8102",),
        description="MLLM replicas' base URLs (flag repeated, or a comma-separated or JSON "
        "list); each call goes to the healthy one with the fewest calls in flight; empty: "
        "rule path only")
    prepare_workers: int = Field(
        0, ge=0, le=64, description="processes beside the event loop that parse each "
        "/v1/decide body and make its rule decision with the rule library "
        "(gateway.prepare_workers), so that the loop parses only what they cannot take and the "
        "rule service is not called; 0: the loop parses and the rule service decides")
    loop_slice_ms: float = Field(
        0.0, ge=0, le=100, description="[ms] a CPU slice for the event loop's thread to ask "
        "the kernel for (Linux 6.12+; services/common/cpu.py), e.g. 0.1: on waking it then "
        "preempts a process of its own priority that is computing instead of waiting out "
        "that one's slice (its prepare workers keep the kernel's); 0: the kernel's slice. "
        "Off by default: in the load test it gained nothing, with or without such a "
        "process (docs/loadtest.md)")
    cpu_latency_us: int | None = Field(
        None, ge=0, le=2**31 - 1, description="[us] while the gateway runs, hold a PM QoS "
        "request on /dev/cpu_dma_latency (services/common/cpu_latency.py) that keeps every CPU "
        "of the machine out of idle states slower to leave than this; 0: idle CPUs poll, so "
        "a request never waits for one to wake (an edge box whose MLLM is on its "
        "accelerator), at the power the idle states save; needs write access to the device "
        "(the gateway refuses to start without it); unset: none held")
    prepare_workers_nice: int = Field(
        5, ge=0, le=19, description="with prepare_workers: how many steps below the gateway's "
        "CPU priority they run (in its session: services/common/cpu.py), so that the event "
        "loop, which answers and sheds, is not starved by the work it hands out")
    loop_prepare_share: float = Field(
        0.0, ge=0, le=1, description="with prepare_workers: the most of its time (over the "
        "last LOOP_SHARE_WINDOW_S) the event loop spends preparing bodies itself; past it, a "
        "body no worker took in time waits at one until its deadline, and is shed (503) if "
        "none answered it by then, instead of holding back every other answer; 0: the loop "
        "prepares only what no worker can (none running, or no time to send one) "
        "(gateway.service)")
    rule_client: Literal["fast", "httpx"] = Field(
        "fast", description="fast: the minimal keep-alive HTTP/1.1 client (gateway.http11, "
        "a fraction of httpx's CPU per call: bench/rule_transports.py); httpx: "
        "httpx.AsyncClient (also https)")
    mllm_client: Literal["fast", "httpx"] = Field(
        "fast", description="the MLLM calls' client, as rule_client: fast: gateway.http11 "
        "(the event loop's CPU per call a fraction of httpx's: bench/mllm_transports.py); "
        "httpx: httpx.AsyncClient (also https)")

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
                                         "that window, its spread the distance to the latency "
                                         "at the same rank from the other end: a request "
                                         "waits for a call only when it can plausibly answer "
                                         "within its budget and the spread is within it too")
    window_frames: int = Field(5, ge=1, le=32,
                               description="frames per MLLM window: the paper's Bench2Drive "
                               "windows hold 5")
    window_span_s: float = Field(1.6, ge=0,
                                 description="[s] oldest to newest frame of a window: the "
                                 "paper's range(cur-19, cur+1, 4) at 10 Hz")

    arbitration: ArbitrationConfig = Field(
        default_factory=ArbitrationConfig, description="how far the MLLM may move the rule's "
        "decision, its verdicts' freshness and the braking threshold "
        "(gateway.arbitration.ArbitrationConfig)")

    # resilience
    breaker_failures: int = Field(3, ge=1, description="consecutive failures that open a "
                                  "breaker")
    breaker_reset_s: float = Field(5.0, gt=0, description="[s] an open breaker waits this long "
                                   "before letting one probe through (half-open)")
    mllm_max_inflight: int = Field(8, ge=1, description="MLLM calls in flight per replica, "
                                   "all streams together; with every healthy replica at it no "
                                   "call is sent (mllm_saturated), none is queued")
    rule_max_connections: int = Field(32, ge=1, description="pooled connections to the rule "
                                      "service")
    max_streams: int = Field(64, ge=1, description="streams kept (least recently used "
                             "evicted first); frames held: at most max_streams x "
                             "(window_frames + 1)")
    stream_idle_s: float = Field(60.0, gt=0, description="[s] a stream silent this long (wall "
                                 "clock) is forgotten")
    max_streams_per_client: int = Field(
        16, ge=1, description="streams one authenticated client may hold; one more is a 429 "
        "(no client can evict another's streams)")
    max_timestamp_step_s: float = Field(
        10.0, gt=0, description="[s] a request may step its stream's clock forward by at "
        "most this (from the furthest it went: this episode's or the previous one's); more is "
        "a 422")
    reorder_window_s: float = Field(
        1.0, ge=0, description="[s] a request behind its stream's clock by at most this is "
        "out of order (a later one overtook it): decided by the rules and the verdicts older "
        "than it, the stream unchanged; further back starts a new episode")
    connections: ConnectionSettings = Field(
        default_factory=ConnectionSettings, description="connection hygiene: read timeouts, "
        "the connection cap, requests at once (services/common/server.py)")
    max_body_bytes: int = Field(4_000_000, ge=1024, description="[bytes] a /v1/decide body: "
                                "one 2 MB base64 frame plus a full scene")
    limits: Limits = Field(default_factory=Limits,
                           description="caps on what one request may hold (proto.Limits): "
                           "keep them the rule service's, so that what the gateway accepts "
                           "the rule service does too")

    # decision log
    log_path: Path | None = Field(Path("decisions.jsonl"),
                                  description="JSON-lines decision log; empty: no log")
    log_flush_ms: float = Field(100.0, gt=0, le=1000,
                                description="[ms] fsync the log at least this often")
    log_max_bytes: int = Field(64_000_000, ge=4096,
                               description="[bytes] rotate the log past this size")
    log_backups: int = Field(5, ge=0, description="rotated files kept (decisions.jsonl.1, ...)")
    log_hmac_key_file: Path | None = Field(
        None, description="file holding the key (at least 16 bytes, read at start) to sign "
        "every log line with HMAC-SHA256, so that the chain cannot be rebuilt without it; "
        "none: the hash chain only")

    # who may call
    allowed_hosts: Annotated[tuple[str, ...], NoDecode] = Field(
        LOOPBACK_HOSTS, description="Host header values (without the port) a request may "
        "carry, else 400 (DNS rebinding); * for any; add the names clients use off loopback")
    allowed_origins: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="Origin header values a request may carry, else 403 (a web page's "
        "cross-site POST); none by default: an AD stack sends no Origin; * for any")
    docs: bool = Field(True, description="serve /docs (Swagger UI with its files from the "
                       "package) and /openapi.json")
    upstream_token_file: Path | None = Field(
        None, description="file holding the bearer token the gateway sends to the rule and "
        "MLLM services (their auth_tokens_file lists its hash); none: no token sent")

    log_level: Literal["debug", "info", "warning", "error"] = Field(
        "warning", description="uvicorn's log level")

    def __init__(self, **values: Any) -> None:
        if MLLM_URL_ALIAS in values:  # the alias of one replica's days
            if "mllm_urls" in values:
                raise TypeError("give mllm_urls or its alias mllm_url, not both")
            values["mllm_urls"] = values.pop(MLLM_URL_ALIAS)
        super().__init__(**values)

    @classmethod
    def settings_customise_sources(cls, settings_cls: type[BaseSettings],
                                   init_settings: PydanticBaseSettingsSource,
                                   env_settings: PydanticBaseSettingsSource,
                                   dotenv_settings: PydanticBaseSettingsSource,
                                   file_secret_settings: PydanticBaseSettingsSource,
                                   ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, _FlatArbitrationEnv(settings_cls),
                _SingleMllmUrlEnv(settings_cls), dotenv_settings, file_secret_settings)

    @model_validator(mode="before")
    @classmethod
    def _flat_arbitration(cls, data: Any) -> Any:
        """The arbitration's fields given flat (`GatewaySettings(brake_threshold=0.6)`) go
        into `arbitration`, over what it holds otherwise."""
        if not isinstance(data, dict) or not any(k in data for k in _ARBITRATION_FIELDS):
            return data
        data = dict(data)
        flat = {k: data.pop(k) for k in _ARBITRATION_FIELDS if k in data}
        nested = data.get("arbitration") or {}
        if isinstance(nested, ArbitrationConfig):
            nested = nested.model_dump()
        data["arbitration"] = {**nested, **flat}
        return data

    @field_validator("allowed_hosts", "allowed_origins", mode="before")
    @classmethod
    def _name_list(cls, value: object) -> object:
        """A comma-separated string or JSON list, or a list of them, as a tuple of names."""
        if isinstance(value, str) and value.strip().startswith("["):
            value = json.loads(value)
        items = [value] if isinstance(value, str) else value
        if isinstance(items, (list, tuple)) and all(isinstance(i, str) for i in items):
            return tuple(n.strip() for i in items for n in i.split(",") if n.strip())
        return value

    @field_validator("mllm_urls", mode="before")
    @classmethod
    def _url_list(cls, value: object) -> object:
        return parse_url_list(value)

    @field_validator("mllm_urls")
    @classmethod
    def _urls_valid(cls, urls: tuple[str, ...]) -> tuple[str, ...]:
        out = tuple(url.rstrip("/") for url in urls)
        for url in out:
            if not url.startswith(("http://", "https://")) or not url.split("://", 1)[1]:
                raise ValueError(f"{url!r} is not an http:// or https:// base URL")
        if len(set(out)) != len(out):
            raise ValueError(f"a replica is listed twice: {list(out)}")
        return out

    @model_validator(mode="after")
    def _coherent(self) -> GatewaySettings:
        if self.margin_ms >= self.budget_ms:
            raise ValueError(f"margin_ms ({self.margin_ms}) must be below budget_ms "
                             f"({self.budget_ms})")
        if self.rule_client == "fast" and self.rule_url.lower().startswith("https://"):
            raise ValueError(f"rule_url {self.rule_url!r} is https: rule_client fast speaks "
                             "plain http only; set rule_client httpx")
        secure = [url for url in self.mllm_urls if url.lower().startswith("https://")]
        if self.mllm_client == "fast" and secure:
            raise ValueError(f"mllm_urls {secure} are https: mllm_client fast speaks plain "
                             "http only; set mllm_client httpx")
        return self

    @field_validator("log_path", "log_hmac_key_file", "upstream_token_file", mode="before")
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        return None if value == "" else value

    @property
    def upstream_token(self) -> str | None:
        """The token in `upstream_token_file` (read when the gateway starts)."""
        if self.upstream_token_file is None:
            return None
        return self.upstream_token_file.read_text().strip() or None

    @property
    def window_spacing_s(self) -> float:
        """[s] spacing of the frames kept for the MLLM window."""
        return self.window_span_s / max(1, self.window_frames - 1)
