"""Rule + MLLM in-process: the gateway's pure arbitration over an in-process MLLM.

When to ask the MLLM is the gateway's own policy (`gateway.arbitration.mllm_due`): when
the rule's action is not normal, or when `mllm_interval_s` (stream clock) has passed since
the last call; its window is the last `window_frames` frames about `window_span_s` wide, oldest
first. In-process the answer is computed synchronously and becomes available
`mllm_latency_s` later on the *simulated* clock (0: at once), so results do not depend on
this machine's speed. `mllm_only=True` is the `mllm` configuration: the MLLM decides alone
(no AEB-Prompt, no rule action; normal until its first verdict).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import proto

from .deciders import response_from_rule

__all__ = ["DualDecider", "InProcessMllm"]


class InProcessMllm:
    """The MLLM service's model runner without the web shell (the embedded tiny model by
    default, built into the service's cache directory on first use)."""

    def __init__(self, model_dir: str | None = None, mode: proto.Mode = proto.Mode.DECISION,
                 max_new_tokens: int = 32) -> None:
        try:
            from services.mllm_aeb.config import default_cache_dir
            from services.mllm_aeb.frames import decode_frames
            from services.mllm_aeb.jobs import Job
            from services.mllm_aeb.model import DualAEBModel
            from services.mllm_aeb.runner import ModelRunner
            from services.mllm_aeb.tiny import ensure_tiny
        except ImportError as exc:  # pragma: no cover - depends on the installation
            raise RuntimeError(f"the in-process MLLM needs services.mllm_aeb and torch "
                               f"(pip install -e '.[mllm]'): {exc}") from exc
        path = model_dir or str(ensure_tiny(default_cache_dir()))
        self._model = DualAEBModel.from_pretrained(path)
        self._runner = ModelRunner(self._model, max_new_tokens=max_new_tokens)
        self._decode, self._job, self._mode = decode_frames, Job, mode

    @property
    def name(self) -> str:
        return self._runner.name

    def infer(self, frames: list[str], aeb_prompt: str) -> proto.InferResponse:
        t0 = time.perf_counter()
        pixels = self._decode(frames, self._runner.preprocessing, max_frames=32,
                              max_pixels=4096 * 4096)
        result = self._runner.run_batch([self._job(pixels, aeb_prompt, self._mode)])[0]
        return proto.InferResponse(
            action=result.action, brake_probability=min(1.0, max(0.0, result.brake_probability)),
            answers=proto.Answers(scenario=result.answers.get("scenario"),
                                  objects=result.answers.get("objects"),
                                  decision=result.answers.get("decision")),
            model=self.name, batch_size=1,
            timings_ms=proto.InferTimings(queue=0.0, compute=(time.perf_counter() - t0) * 1e3))


Infer = Callable[[list[str], str], proto.InferResponse]


@dataclass
class _Pending:
    ready_at: float  # [s] stream clock
    response: proto.InferResponse
    window_end: float  # [s] newest frame it saw
    judged: proto.Action
    judged_agent_id: str | None = None


class DualDecider:
    def __init__(self, infer: Infer, *, mllm_interval_s: float = 2.5,
                 mllm_latency_s: float = 0.0, window_frames: int = 5,
                 window_span_s: float = 1.6, mllm_only: bool = False, rule_config=None,
                 arbitration_config=None) -> None:
        from gateway.arbitration import ArbitrationConfig, Verdict, arbitrate, mllm_due
        from services.rule_aeb import RuleConfig, assess
        self.name = "mllm" if mllm_only else "dual"
        self._infer = infer
        self._assess, self._rule_cfg = assess, rule_config or RuleConfig()
        self._arbitrate, self._verdict_cls, self._due = arbitrate, Verdict, mllm_due
        self._arb_cfg = arbitration_config or ArbitrationConfig()
        self.interval, self.latency = mllm_interval_s, mllm_latency_s
        self.window_frames, self.span = window_frames, window_span_s
        self.mllm_only = mllm_only
        self.spacing = window_span_s / max(window_frames - 1, 1)
        self.reset()

    def reset(self) -> None:
        self._frames: list[tuple[float, str]] = []
        self._last_call: float | None = None
        self._pending: _Pending | None = None
        self._verdict: _Pending | None = None

    def wants_frame(self, t: float) -> bool:
        """Frames on the window's spacing grid (and the first one)."""
        if not self._frames:
            return True
        return t - self._frames[-1][0] >= 0.9 * self.spacing

    def _window(self) -> tuple[list[str], float] | None:
        if not self._frames:
            return None
        kept = self._frames[-self.window_frames:]
        return [f for _, f in kept], kept[-1][0]

    def decide(self, request: proto.DecideRequest) -> proto.DecideResponse:
        t0 = time.perf_counter()
        t = request.timestamp
        if request.frame is not None:
            self._frames.append((t, request.frame))
            self._frames = self._frames[-self.window_frames:]
        rule = self._assess(request.scene, self._rule_cfg)
        if self._pending is not None and t >= self._pending.ready_at - 1e-9:
            self._verdict, self._pending = self._pending, None
        fresh_now = False
        wanted = self._due(proto.Action.NORMAL if self.mllm_only else rule.action,
                           self._last_call, t, self.interval)
        window = self._window()
        mllm_ms = None
        if wanted and self._pending is None and window is not None:
            frames, end = window
            prompt = "" if self.mllm_only else rule.aeb_prompt
            tm = time.perf_counter()
            resp = self._infer(frames, prompt)
            mllm_ms = (time.perf_counter() - tm) * 1e3
            self._last_call = t
            job = _Pending(t + self.latency, resp, end, proto.Action(rule.action),
                           rule.critical_agent_id)
            if self.latency <= 0:
                self._verdict, fresh_now = job, True
            else:
                self._pending = job
        v = self._verdict
        verdict = None
        if v is not None:
            verdict = self._verdict_cls(v.response, t - v.window_end, cached=not fresh_now,
                                        judged_action=None if self.mllm_only else v.judged,
                                        judged_agent_id=v.judged_agent_id)
        total = (time.perf_counter() - t0) * 1e3
        if self.mllm_only:
            return self._mllm_alone(rule, verdict, total, mllm_ms)
        final = self._arbitrate(rule, verdict, config=self._arb_cfg)
        return proto.DecideResponse(
            action=final.action, brake=final.brake, brake_signal=final.brake_signal,
            source=final.source, fallback_reason=None, rule=rule,
            mllm=v.response if (v is not None and fresh_now) else None,
            mllm_age_s=round(verdict.age_s, 6) if verdict is not None else None,
            timings_ms=proto.DecideTimings(rule=rule.compute_ms, mllm=mllm_ms, total=total),
            reason=final.reason)

    def _mllm_alone(self, rule, verdict, total, mllm_ms) -> proto.DecideResponse:
        if verdict is None or verdict.age_s > self._arb_cfg.mllm_fresh_s:
            return response_from_rule(rule.model_copy(update={"action": proto.Action.NORMAL,
                                                              "brake": False}), total,
                                      reason="mllm only: no fresh verdict, normal")
        y = proto.Action(verdict.response.action)
        return proto.DecideResponse(
            action=y, brake=y is proto.Action.EMERGENCY_BRAKING,
            brake_signal=float(verdict.response.brake_probability),
            source=proto.Source.MLLM_CACHED if verdict.cached else proto.Source.MLLM,
            fallback_reason=None, rule=rule, mllm=None if verdict.cached else verdict.response,
            mllm_age_s=round(verdict.age_s, 6),
            timings_ms=proto.DecideTimings(rule=rule.compute_ms, mllm=mllm_ms, total=total),
            reason=f"mllm only: {y.value}")

    def close(self) -> None:
        pass
