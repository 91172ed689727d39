"""Rule + MLLM in-process: the gateway's DecideService on the simulated clock, with
stand-in MLLMs."""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import random
import time
from pathlib import Path

import pytest

import proto
from gateway.decision_log import read_log
from sim.deciders import RuleDecider
from sim.dual import DualDecider, sim_settings
from sim.metrics import scenario_metrics
from sim.runner import RunnerConfig, run_scenario
from sim.scenarios import paper_suite

SMALL = RunnerConfig(frame_width=64, frame_height=64)
TRUCK = next(s for s in paper_suite() if s.name == "paper-face-truck-60kmh-truck30")


def answer(action: proto.Action, p: float, model: str = "scripted") -> proto.InferResponse:
    return proto.InferResponse(action=action, brake_probability=p,
                               answers=proto.Answers(decision=f"{action.value}."), model=model,
                               batch_size=1, timings_ms=proto.InferTimings(queue=0.0, compute=0.0))


class ScriptedMllm:
    """Answers every window with one action; records what it was shown."""

    def __init__(self, action: proto.Action, p: float) -> None:
        self.action, self.p = action, p
        self.calls: list[tuple[int, str]] = []

    def __call__(self, request: proto.InferRequest) -> proto.InferResponse:
        frames = request.frames
        assert all(base64.b64decode(f)[:8] == b"\x89PNG\r\n\x1a\n" for f in frames)  # PNG
        self.calls.append((len(frames), request.aeb_prompt))
        return answer(self.action, self.p)


class EchoMllm:
    """Answers the action its AEB-Prompt states (what the shipped model mostly does)."""

    WORDS = {"I decide to brake": proto.Action.EMERGENCY_BRAKING,
             "I decide to give an early warning": proto.Action.EARLY_WARNING}

    def __call__(self, request: proto.InferRequest) -> proto.InferResponse:
        said = next((a for w, a in self.WORDS.items() if w in (request.aeb_prompt or "")),
                    proto.Action.NORMAL)
        return answer(said, 0.95 if said is proto.Action.EMERGENCY_BRAKING else 0.05)


class Recording(DualDecider):
    """A DualDecider that keeps what the gateway's service answered."""

    def __init__(self, *args, **kwargs) -> None:
        self.responses: list[proto.DecideResponse] = []
        super().__init__(*args, **kwargs)

    def decide(self, request: proto.DecideRequest) -> proto.DecideResponse:
        response = super().decide(request)
        self.responses.append(response)
        return response


def run(decider: DualDecider, scenario=TRUCK, config: RunnerConfig | None = SMALL):
    try:
        return run_scenario(scenario, decider, config, decider.name)
    finally:
        decider.close()


def test_a_verdict_of_normal_filters_the_phantom_pedestrian() -> None:
    rule = scenario_metrics(run_scenario(TRUCK, RuleDecider(), SMALL, "rule"))
    mllm = ScriptedMllm(proto.Action.NORMAL, 0.05)
    pure = DualDecider(mllm, settings=sim_settings(hard_brake_floor_s=0.0), mllm_latency_s=0.0)
    dual = scenario_metrics(run(pure))
    assert rule["needless_brakes"] >= 1 and not rule["success"]
    assert dual["needless_brakes"] == 0 and dual["success"]
    assert dual["decisions_by_source"].get("mllm", 0) >= 1
    assert max(n for n, _ in mllm.calls) == 5  # the paper's 5-frame window
    assert any(p.startswith("Initial decision") for _, p in mllm.calls)  # the AEB-Prompt


def test_the_safety_floor_still_brakes_for_the_phantom() -> None:
    """With a safety floor (1.0 s) a rule emergency brake close to contact stands over the
    MLLM's normal, so the phantom still brakes the car, in bursts."""
    mllm = ScriptedMllm(proto.Action.NORMAL, 0.05)
    floored = DualDecider(mllm, settings=sim_settings(hard_brake_floor_s=1.0), mllm_latency_s=0.0)
    dual = scenario_metrics(run(floored))
    assert dual["needless_brakes"] >= 1
    assert dual["decisions_by_source"].get("rule", 0) >= 1


def test_the_braking_head_brakes_over_a_calm_answer() -> None:
    """The head at the threshold brakes whatever the answer says (the gateway's setting,
    used in-process too); a higher threshold leaves the answer's normal."""
    for threshold, braked in ((0.5, True), (0.7, False)):
        mllm = ScriptedMllm(proto.Action.NORMAL, 0.6)
        decider = Recording(mllm, settings=sim_settings(brake_threshold=threshold),
                            mllm_only=True)
        log = run(decider)
        verdicts = [r for r in decider.responses if r.source != "rule"]
        assert verdicts and all(r.brake is braked for r in verdicts)
        assert ("emergency_braking" in {d.action for d in log.decisions}) is braked
        if braked:
            assert all("brakes over the answer's normal" in r.reason for r in verdicts)


def test_mllm_only_and_the_trigger_interval() -> None:
    counts = {}
    for interval in (0.5, 2.5, 5.0):
        mllm = ScriptedMllm(proto.Action.NORMAL, 0.1)
        decider = DualDecider(mllm, settings=sim_settings(mllm_interval_s=interval),
                              mllm_only=True)
        log = run(decider)
        counts[interval] = len(mllm.calls)
        assert all(p == "" for _, p in mllm.calls)  # alone: no rule prompt
        assert {d.action for d in log.decisions} == {"normal"}
        assert {d.rule_action for d in log.decisions} == {"normal"}  # no rule sees hazards
    assert counts[0.5] > counts[2.5] > counts[5.0] >= 1


class NumberedMllm:
    """Answers normal with a brake probability that names the call (0.001 x its number), and
    records the simulated time of each call."""

    def __init__(self, decider_clock) -> None:
        self.clock = decider_clock
        self.called_at: list[float] = []

    def __call__(self, request: proto.InferRequest) -> proto.InferResponse:
        self.called_at.append(self.clock())
        return answer(proto.Action.NORMAL, 0.001 * len(self.called_at))


def test_a_verdict_is_not_used_before_its_simulated_latency() -> None:
    """A call made at t is pending until t + latency: no decision uses its verdict earlier,
    and the first decision at or after that time does."""
    latency = 0.75  # between two 0.1 s ticks
    holder: dict[str, DualDecider] = {}
    mllm = NumberedMllm(lambda: holder["d"].clock())
    decider = holder["d"] = Recording(mllm, mllm_latency_s=latency)
    log = run(decider)
    assert len(mllm.called_at) >= 3 and mllm.called_at[0] == 0.0
    used = []
    for record, response in zip(log.decisions, decider.responses, strict=True):
        if response.mllm is None:
            continue
        call = round(response.mllm.brake_probability / 0.001) - 1
        assert mllm.called_at[call] + latency <= record.t + 1e-9, (record.t, call)
        used.append((record.t, call))
    assert used[0] == (pytest.approx(0.8), 0)  # the first tick after 0.75 s
    before = [r for r, d in zip(decider.responses, log.decisions, strict=True) if d.t < 0.75]
    assert all(r.source == "rule" for r in before)
    assert before[0].fallback_reason == "mllm_pending"  # the call it sent was still running


def _comparable(record) -> dict:
    return {k: v for k, v in dataclasses.asdict(record).items() if k != "latency_ms"}


class JitteryMllm(ScriptedMllm):
    """Takes a random wall time to answer (a CPU as slow as it likes)."""

    def __init__(self, seed: int) -> None:
        super().__init__(proto.Action.EARLY_WARNING, 0.3)
        self.rng = random.Random(seed)

    def __call__(self, request: proto.InferRequest) -> proto.InferResponse:
        if self.rng.random() < 0.5:
            time.sleep(self.rng.uniform(0.0, 0.06))  # past the budget's 45 ms, in wall time
        return super().__call__(request)


def test_decisions_do_not_depend_on_the_machine() -> None:
    """Two runs through DecideService, with an MLLM whose wall time varies past the budget,
    decide alike, down to the timings: every wait is on the simulated clock."""
    runs = []
    for seed in (1, 2):
        decider = Recording(JitteryMllm(seed))  # the verdict lands 0.68 s after its call
        log = run(decider)
        runs.append(([_comparable(d) for d in log.decisions],
                     [(r.action, r.source, r.brake_signal, r.fallback_reason, r.reason,
                       r.mllm_age_s, r.timings_ms.mllm, r.timings_ms.total)
                      for r in decider.responses]))
    assert runs[0] == runs[1]
    answers = runs[0][1]
    assert {"rule", "mllm_cached"} <= {source for _, source, *_ in answers}
    assert "mllm_pending" in {fallback for _, _, _, fallback, *_ in answers}  # while running
    # only the first call, with no latency measured yet, is waited for: budget less margin
    assert [mllm_ms for *_, mllm_ms, _ in answers if mllm_ms is not None] == [45.0]


def test_the_closed_loop_records_what_the_gateway_answered_and_logged(tmp_path: Path) -> None:
    """One path: the runner's records, the service's answers and the gateway's own decision
    log agree decision by decision."""
    path = tmp_path / "decisions.jsonl"
    decider = Recording(ScriptedMllm(proto.Action.NORMAL, 0.05),
                        settings=sim_settings(log_path=path))
    log = run(decider)
    logged = read_log(path)
    assert len(logged) == len(log.decisions) == len(decider.responses)
    for record, response, line in zip(log.decisions, decider.responses, logged, strict=True):
        assert (record.action, record.source, record.brake_signal, record.fallback_reason) == (
            response.action, response.source, response.brake_signal, response.fallback_reason)
        assert (record.rule_action, record.ttc, record.critical_agent_id) == (
            response.rule.action, response.rule.time_to_collision,
            response.rule.critical_agent_id)
        assert line["timestamp"] == pytest.approx(record.t, abs=1e-6)
        assert (line["action"], line["source"], line["brake_signal"], line["fallback_reason"],
                line["reason"]) == (record.action, record.source, record.brake_signal,
                                    record.fallback_reason, response.reason)
        assert line["rule"]["action"] == record.rule_action
    assert {line["mllm_call"] for line in logged} >= {"sent", "not_due"}


class WindowLog(ScriptedMllm):
    def __init__(self) -> None:
        super().__init__(proto.Action.NORMAL, 0.05)
        self.windows: list[tuple[str, ...]] = []

    def __call__(self, request: proto.InferRequest) -> proto.InferResponse:
        self.windows.append(tuple(hashlib.sha256(f.encode()).hexdigest()[:12]
                                  for f in request.frames))
        return super().__call__(request)


class EveryFrame(Recording):
    def wants_frame(self, request: proto.DecideRequest) -> bool:
        return True


def test_rendering_only_the_frames_the_gateway_uses_changes_nothing() -> None:
    """The decider renders the frames the service keeps or sends (fewer); the
    MLLM sees the same windows and the loop decides the same as with a frame every time."""
    out = []
    for cls in (Recording, EveryFrame):
        mllm = WindowLog()
        log = run(cls(mllm, settings=sim_settings(hard_brake_floor_s=0.0)))
        out.append((mllm.windows, [_comparable(d) for d in log.decisions]))
    assert out[0] == out[1] and len(out[0][0]) >= 3


def _brake_light_reader(request: proto.InferRequest) -> proto.InferResponse:
    """A stand-in that reads only the brake-light cue: strongly red pixels in the newest
    frame -> early warning. Not a model: it shows the frames carry the cue of case (a)."""
    import io

    import numpy as np
    from PIL import Image
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(request.frames[-1])))
                     .convert("RGB"))
    img = img.astype(int)
    lit = int(((img[..., 0] > 220) & (img[..., 1] < 90) & (img[..., 2] < 90)).sum())
    act = proto.Action.EARLY_WARNING if lit >= 4 else proto.Action.NORMAL
    return answer(act, 0.4 if lit >= 4 else 0.05, model="brake-lights")


def test_reading_the_brake_lights_saves_the_occluded_pedestrian() -> None:
    case = next(s for s in paper_suite() if s.name == "paper-occluded-pedestrian-60kmh")
    rule = run_scenario(case, RuleDecider(), config_name="rule")
    dual = run(DualDecider(_brake_light_reader, settings=sim_settings(mllm_interval_s=0.5),
                           mllm_latency_s=0.68), case, None)
    assert rule.collision is not None  # hidden until too late for the rule alone
    assert dual.collision is None
    first = next(d for d in dual.decisions if d.action != "normal")
    assert first.action == "early_warning" and first.source.startswith("mllm")


def test_the_cli_sets_the_in_process_gateways_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    """One source: the gateway's settings (defaults, then its environment), then the sim's
    flags that map onto them."""
    import argparse

    from sim.cli import add_arguments, in_process_settings

    def parse(*argv: str) -> argparse.Namespace:
        parser = argparse.ArgumentParser()
        add_arguments(parser)
        return parser.parse_args(["--out", "x", "--config", "dual", *argv])

    args = parse()
    settings = in_process_settings(args)
    assert (settings.arbitration.brake_threshold, settings.mllm_interval_s,
            settings.log_path) == (0.5, 2.5, None)
    assert args.mllm_latency == 0.68 and args.model is None
    monkeypatch.setenv("DUAL_AEB_GATEWAY_BRAKE_THRESHOLD", "0.7")
    assert in_process_settings(parse()).arbitration.brake_threshold == 0.7
    given = in_process_settings(parse("--brake-threshold", "0.6", "--mllm-interval", "0.5",
                                      "--mllm-mode", "signal", "--hard-brake-floor", "0",
                                      "--budget-ms", "40", "--decision-log", "d.jsonl"))
    assert (given.arbitration.brake_threshold, given.mllm_interval_s, given.mllm_mode,
            given.budget_ms, given.arbitration.hard_brake_floor_s, str(given.log_path)) == (
                0.6, 0.5, "signal", 40.0, 0.0, "d.jsonl")
    named = in_process_settings(parse("--mllm-interval-s", "5", "--hard-brake-floor-s", "2"))
    # the gateway's names
    assert (named.mllm_interval_s, named.arbitration.hard_brake_floor_s) == (5.0, 2.0)


def test_an_echoed_brake_ends_with_the_rules_own() -> None:
    """The occluded pedestrian at 40 km/h: an MLLM that repeats the rule's prompt brakes
    exactly as long as the rule: its echo of the brake does not hold the stopped car for the
    verdict's freshness (`escalate_echoes` lets it: three times the braking)."""
    scenario = next(s for s in paper_suite() if s.name == "paper-occluded-pedestrian-40kmh")
    rule = scenario_metrics(run_scenario(scenario, RuleDecider(), SMALL, "rule"))
    echo = scenario_metrics(run(DualDecider(EchoMllm(), mllm_latency_s=0.68), scenario))
    assert rule["success"] and echo["success"] and not echo["collided"]
    assert echo["decisions_by_action"] == rule["decisions_by_action"]
    held = DualDecider(EchoMllm(), settings=sim_settings(escalate_echoes=True),
                       mllm_latency_s=0.68)
    braked = scenario_metrics(run(held, scenario))["decisions_by_action"]["emergency_braking"]
    assert braked >= 2 * rule["decisions_by_action"]["emergency_braking"]
