"""`ConnectionSettings`: how every service is served, applied by `services.common.server`:
connection hygiene, and who may connect (`services.common.auth`). Pure pydantic, so settings
modules import no web stack."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

__all__ = ["ConnectionSettings"]


class ConnectionSettings(BaseModel):
    """Connection hygiene of one service (nested in its settings; flags without a prefix)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    header_timeout_s: float = Field(5.0, gt=0, le=300, description="[s] from a connection's "
                                    "opening, or a request's first byte, to its complete "
                                    "headers; then 408 and close")
    body_timeout_s: float = Field(5.0, gt=0, le=300, description="[s] from the end of a "
                                  "request's headers to the end of its body; then 408 and "
                                  "close")
    keep_alive_s: float = Field(5.0, gt=0, le=300, description="[s] an idle connection "
                                "between requests is closed after this")
    max_header_bytes: int = Field(64 * 1024, ge=1024, le=16 * 1024 * 1024,
                                  description="[bytes] a request's line and headers; past it "
                                  "431 and close")
    max_connections: int = Field(1024, ge=1, description="open connections; each one more "
                                 "closes the longest-idle connection")
    max_concurrency: int = Field(256, ge=1, description="complete requests in progress at "
                                 "once (a body still arriving does not count); one more is "
                                 "answered 503 with Retry-After")
    auth_tokens_file: Path | None = Field(
        None, description="file of 'NAME SHA256HEX' lines (dual-aeb token new NAME): every "
        "request but /healthz and /readyz needs Authorization: Bearer <token> (401 else); "
        "none: no authentication, and then only a loopback bind")
    auth_token_hashes: tuple[str, ...] = Field(
        (), description="'NAME:SHA256HEX' entries, the same as auth_tokens_file's lines, for "
        "a deployment that passes them in the environment (a JSON list); both may be given")
    allow_unauthenticated_bind: bool = Field(
        False, description="serve a non-loopback address without auth_tokens_file (warns); "
        "only on a network that is the vehicle's alone")

    @field_validator("auth_tokens_file", mode="before")
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        return None if value == "" else value

