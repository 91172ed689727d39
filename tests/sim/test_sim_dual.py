"""Rule + MLLM in-process through the gateway's arbitration, with a scripted stand-in MLLM."""

from __future__ import annotations

import base64

import proto
from gateway.arbitration import ArbitrationConfig
from sim.deciders import RuleDecider
from sim.dual import DualDecider
from sim.metrics import scenario_metrics
from sim.runner import RunnerConfig, run_scenario
from sim.scenarios import paper_suite

SMALL = RunnerConfig(frame_width=64, frame_height=64)
TRUCK = next(s for s in paper_suite() if s.name == "paper-face-truck-60kmh-truck30")


class ScriptedMllm:
    """Answers every window with one action; records what it was shown."""

    def __init__(self, action: proto.Action, p: float) -> None:
        self.action, self.p = action, p
        self.calls: list[tuple[int, str]] = []

    def __call__(self, frames: list[str], prompt: str) -> proto.InferResponse:
        assert all(base64.b64decode(f)[:8] == b"\x89PNG\r\n\x1a\n" for f in frames)  # PNG
        self.calls.append((len(frames), prompt))
        return proto.InferResponse(action=self.action, brake_probability=self.p,
                                   answers=proto.Answers(decision=f"{self.action.value}."),
                                   model="scripted", batch_size=1,
                                   timings_ms=proto.InferTimings(queue=0.0, compute=0.0))


def test_a_verdict_of_normal_filters_the_phantom_pedestrian() -> None:
    rule = scenario_metrics(run_scenario(TRUCK, RuleDecider(), SMALL, "rule"))
    mllm = ScriptedMllm(proto.Action.NORMAL, 0.05)
    pure = DualDecider(mllm, arbitration_config=ArbitrationConfig(hard_brake_floor_s=0.0))
    dual = scenario_metrics(run_scenario(TRUCK, pure, SMALL, "dual"))
    assert rule["needless_brakes"] >= 1 and not rule["success"]
    assert dual["needless_brakes"] == 0 and dual["success"]
    assert dual["decisions_by_source"].get("mllm", 0) >= 1
    assert max(n for n, _ in mllm.calls) == 5  # the paper's 5-frame window
    assert any(p.startswith("Initial decision") for _, p in mllm.calls)  # the AEB-Prompt


def test_the_safety_floor_still_brakes_for_the_phantom() -> None:
    """With the gateway's default floor (1.0 s) a rule emergency brake close to contact
    stands over the MLLM's normal, so the phantom still brakes the car, in bursts."""
    mllm = ScriptedMllm(proto.Action.NORMAL, 0.05)
    dual = scenario_metrics(run_scenario(TRUCK, DualDecider(mllm), SMALL, "dual"))
    assert dual["needless_brakes"] >= 1
    assert dual["decisions_by_source"].get("rule", 0) >= 1


def test_mllm_only_and_the_trigger_interval() -> None:
    counts = {}
    for interval in (0.5, 2.5, 5.0):
        mllm = ScriptedMllm(proto.Action.NORMAL, 0.1)
        log = run_scenario(TRUCK, DualDecider(mllm, mllm_interval_s=interval, mllm_only=True),
                           SMALL, "mllm")
        counts[interval] = len(mllm.calls)
        assert all(p == "" for _, p in mllm.calls)  # alone: no rule prompt
        assert {d.action for d in log.decisions} == {"normal"}
    assert counts[0.5] > counts[2.5] > counts[5.0] >= 1


def test_simulated_latency_delays_the_verdict() -> None:
    mllm = ScriptedMllm(proto.Action.EARLY_WARNING, 0.4)
    log = run_scenario(TRUCK, DualDecider(mllm, mllm_latency_s=1.0), SMALL, "dual")
    first = next(d for d in log.decisions if d.source != "rule")
    assert first.t >= 1.0 and first.source == "mllm_cached"


def _brake_light_reader(frames: list[str], prompt: str) -> proto.InferResponse:
    """A stand-in that reads only the brake-light cue: strongly red pixels in the newest
    frame -> early warning. Not a model: it shows the frames carry the cue of case (a)."""
    import io

    import numpy as np
    from PIL import Image
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(frames[-1]))).convert("RGB"))
    img = img.astype(int)
    lit = int(((img[..., 0] > 220) & (img[..., 1] < 90) & (img[..., 2] < 90)).sum())
    act = proto.Action.EARLY_WARNING if lit >= 4 else proto.Action.NORMAL
    return proto.InferResponse(action=act, brake_probability=0.4 if lit >= 4 else 0.05,
                               answers=proto.Answers(decision=act.value), model="brake-lights",
                               batch_size=1,
                               timings_ms=proto.InferTimings(queue=0.0, compute=0.0))


def test_reading_the_brake_lights_saves_the_occluded_pedestrian() -> None:
    case = next(s for s in paper_suite() if s.name == "paper-occluded-pedestrian-60kmh")
    rule = run_scenario(case, RuleDecider(), config_name="rule")
    dual = run_scenario(case, DualDecider(_brake_light_reader, mllm_interval_s=0.5,
                                          mllm_latency_s=0.68), config_name="dual")
    assert rule.collision is not None  # hidden until too late for the rule alone
    assert dual.collision is None
    first = next(d for d in dual.decisions if d.action != "normal")
    assert first.action == "early_warning" and first.source.startswith("mllm")
