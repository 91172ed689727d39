"""Where the runner's decisions come from: a `Decider` turns a DecideRequest into a response.

- `RuleDecider`: the rule AEB in-process (`services.rule_aeb.assess`), as the gateway's rule
  path answers when no MLLM verdict applies.
- `HttpDecider`: the live gateway, `POST {gateway_url}/v1/decide` over real HTTP (httpx).
- `DualDecider` (`sim.dual`): rule + MLLM in-process through the gateway's own
  `DecideService` on the simulated clock; `mllm_only=True` lets the MLLM decide alone (the
  `mllm` configuration).

Frames travel as base64 PNG. A decider says whether a request wants its frame
(`wants_frame(request)`, asked with the request still frameless), so the runner renders only
then.
"""

from __future__ import annotations

import time
from typing import Protocol

import proto

__all__ = ["Decider", "HttpDecider", "RuleDecider", "response_from_rule"]


class Decider(Protocol):
    name: str

    def wants_frame(self, request: proto.DecideRequest) -> bool:
        """Whether `request` (its stream, timestamp and scene; no frame yet) should carry the
        rendered frame."""
        ...

    def decide(self, request: proto.DecideRequest) -> proto.DecideResponse: ...

    def reset(self) -> None:
        """A new episode (scenario) begins."""
        ...

    def close(self) -> None: ...


def response_from_rule(rule: proto.RuleDecision, total_ms: float,
                       reason: str | None = None) -> proto.DecideResponse:
    """The gateway's answer when the rule decision stands (no MLLM verdict)."""
    signal = {proto.Action.NORMAL: 0.0, proto.Action.EARLY_WARNING: 0.4,
              proto.Action.EMERGENCY_BRAKING: 1.0}[proto.Action(rule.action)]
    return proto.DecideResponse(
        action=rule.action, brake=rule.brake, brake_signal=signal, source=proto.Source.RULE,
        fallback_reason=None, rule=rule, mllm=None, mllm_age_s=None,
        timings_ms=proto.DecideTimings(rule=rule.compute_ms, mllm=None, total=total_ms),
        reason=reason or f"rule: {proto.Action(rule.action).value}, no MLLM verdict")


class RuleDecider:
    """The rule AEB in-process."""

    name = "rule"

    def __init__(self, config=None) -> None:
        from services.rule_aeb import RuleConfig, assess  # the quick path, pure
        self._assess = assess
        self._config = config or RuleConfig()

    def wants_frame(self, request: proto.DecideRequest) -> bool:
        return False

    def decide(self, request: proto.DecideRequest) -> proto.DecideResponse:
        t0 = time.perf_counter()
        rule = self._assess(request.scene, self._config)
        return response_from_rule(rule, (time.perf_counter() - t0) * 1e3)

    def reset(self) -> None:
        pass

    def close(self) -> None:
        pass


class HttpDecider:
    """The live gateway over HTTP. `with_frames`: send the rendered frame every request."""

    def __init__(self, gateway_url: str, *, with_frames: bool, name: str,
                 budget_ms: float | None = None, timeout_s: float = 10.0,
                 client=None) -> None:
        """`client`: an httpx.Client-like object to use instead (e.g. a test client)."""
        import httpx
        self.name = name
        self._with_frames = with_frames
        self._budget_ms = budget_ms
        self._client = client if client is not None else httpx.Client(
            base_url=gateway_url.rstrip("/"), timeout=timeout_s)

    def wants_frame(self, request: proto.DecideRequest) -> bool:
        return self._with_frames

    def decide(self, request: proto.DecideRequest) -> proto.DecideResponse:
        if self._budget_ms is not None and request.budget_ms is None:
            request = request.model_copy(update={"budget_ms": self._budget_ms})
        resp = self._client.post("/v1/decide",
                                 content=request.model_dump_json(exclude_none=True),
                                 headers={"content-type": "application/json"})
        if resp.status_code != 200:
            raise RuntimeError(f"gateway answered {resp.status_code}: {resp.text[:300]} "
                               "(is `dual-aeb up` running at --gateway-url?)")
        return proto.DecideResponse.model_validate_json(resp.content)

    def reset(self) -> None:
        pass

    def close(self) -> None:
        self._client.close()
