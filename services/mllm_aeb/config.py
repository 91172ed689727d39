"""Settings of the MLLM-powered AEB service: one object, every knob an env var and a CLI flag.

Environment variables carry the prefix `DUAL_AEB_MLLM_` (e.g. `DUAL_AEB_MLLM_MAX_BATCH_SIZE=4`);
`dual-aeb serve mllm --max-batch-size 4` sets the same field (flags win over the environment).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from proto import Limits
from services.common.connections import ConnectionSettings

__all__ = ["EMBEDDED_MODEL_DIR", "MLLMSettings", "default_cache_dir", "default_model_dir"]

# the trained default model shipped with the package (`make model` rebuilds it)
EMBEDDED_MODEL_DIR = Path(__file__).resolve().parent / "default_model"


def default_cache_dir() -> Path:
    """Where the embedded tiny model is built on first use (`$XDG_CACHE_HOME/dual-aeb`)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dual-aeb" / "tiny-dual-aeb"


def default_model_dir(cache_dir: Path | None = None) -> Path:
    """The model used when none is named: the trained model shipped in the package, or, in
    a checkout without it, the untrained tiny model built into `cache_dir` on first use."""
    if (EMBEDDED_MODEL_DIR / "dual_aeb.json").is_file():
        return EMBEDDED_MODEL_DIR
    from .tiny import ensure_tiny

    return ensure_tiny(cache_dir or default_cache_dir())


class MLLMSettings(BaseSettings):
    """Knobs of the MLLM service; defaults with units and reasons."""

    model_config = SettingsConfigDict(env_prefix="DUAL_AEB_MLLM_", extra="forbid", frozen=True,
                                      env_nested_delimiter="__")

    # shell
    host: str = Field("127.0.0.1", description="bind address")
    port: int = Field(8102, ge=0, le=65535, description="the contract's MLLM port")
    connections: ConnectionSettings = Field(
        default_factory=ConnectionSettings, description="connection hygiene: read timeouts, "
        "the connection cap, requests at once (services/common/server.py)")
    max_body_bytes: int = Field(
        34_000_000, ge=1,
        description="[bytes] request body cap: 16 frames x 2 MB of base64 plus slack")

    # model
    model: Path | None = Field(
        None, description="model directory (save_pretrained layout); default: the trained "
        "model shipped in the package (services/mllm_aeb/default_model)")
    cache_dir: Path = Field(default_factory=default_cache_dir,
                            description="where the untrained tiny model is built when the "
                            "package ships no trained one")
    device: str = Field("auto", description="auto (cuda if available, else cpu), cpu, cuda, cuda:1")
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = Field(
        "auto", description="auto: bfloat16 on a GPU that supports it, float32 on CPU")
    torch_threads: int = Field(
        0, ge=0, description="CPU threads for torch; 0: torch's default (all cores). 1 is "
        "steadier on a shared machine")
    cpu_idle: bool = Field(
        False, description="run every thread at SCHED_IDLE (Linux): preempted at once by any "
        "other process that wakes, so that on a CPU shared with the rule path and the gateway "
        "the model computes only in their idle time (services/common/cpu.py); `dual-aeb up` "
        "and the compose file turn it on")

    # generation
    max_new_tokens: int = Field(
        32, ge=1, le=1024,
        description="[tokens] cap per answered round (greedy decoding); the paper's answers "
        "are one or two sentences")

    # batching
    max_batch_size: int = Field(8, ge=1, le=256, description="requests per forward")
    max_wait_ms: float = Field(
        5.0, ge=0, le=10_000,
        description="[ms] how long the oldest queued request may wait for company")
    max_queue: int = Field(64, ge=1, description="queued requests before 503")
    default_deadline_ms: float | None = Field(
        None, gt=0, description="[ms] deadline for requests that name none; None: no deadline")
    disconnect_poll_ms: float = Field(
        50.0, gt=0, description="[ms] how often a waiting request checks its client is there")

    limits: Limits = Field(default_factory=Limits,
                           description="caps on what one request may hold (proto.Limits): "
                           "frames per window, frame bytes and pixels, text length")
