"""Property tests: any finite scene the contract admits gives an answer, the same twice."""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from proto import Action, Agent, Ego, PlanPoint, PredictedPose, RuleParams, Scene
from services.rule_aeb import assess

coord = st.floats(-200, 200, allow_nan=False)
heading = st.floats(-7, 7, allow_nan=False)
speed = st.floats(0, 40, allow_nan=False)
size = st.floats(0.1, 20, allow_nan=False)
accel = st.floats(-10, 10, allow_nan=False)


@st.composite
def times(draw: st.DrawFn, n: int) -> list[float]:
    gaps = draw(st.lists(st.floats(0.01, 2.0), min_size=n, max_size=n))
    out, t = [], 0.0
    for gap in gaps:
        t += gap
        out.append(round(t, 6))
    return sorted(set(out))


@st.composite
def agents(draw: st.DrawFn, index: int) -> Agent:
    pred = None
    if draw(st.booleans()):
        ts = draw(times(draw(st.integers(1, 6))))
        pred = [PredictedPose(t=t, x=draw(coord), y=draw(coord), heading=draw(heading))
                for t in ts]
    return Agent(id=f"a{index}", category=draw(st.sampled_from(
        ["vehicle", "pedestrian", "cyclist", "static"])), x=draw(coord), y=draw(coord),
        heading=draw(heading), speed=draw(speed), acceleration=draw(accel),
        yaw_rate=draw(st.floats(-2, 2)), length=draw(size), width=draw(size), prediction=pred)


@st.composite
def scenes(draw: st.DrawFn) -> Scene:
    length = draw(st.floats(2.0, 15.0))
    ego = Ego(x=draw(coord), y=draw(coord), heading=draw(heading), speed=draw(speed),
              acceleration=draw(accel), length=length, width=draw(st.floats(1.0, 3.0)),
              wheelbase=draw(st.none() | st.floats(0.5, length * 0.95)))
    ts = draw(times(draw(st.integers(1, 8))))
    plan = [PlanPoint(t=t, x=draw(coord), y=draw(coord)) for t in ts]
    n = draw(st.integers(0, 12))
    area = None
    if draw(st.booleans()):
        cx, cy, angle = draw(coord), draw(coord), draw(heading)
        half_l, half_w = draw(st.floats(0.5, 300)), draw(st.floats(0.5, 300))
        corners = [(half_l, half_w), (-half_l, half_w), (-half_l, -half_w), (half_l, -half_w)]
        area = [[[cx + math.cos(angle) * u - math.sin(angle) * v,
                  cy + math.sin(angle) * u + math.cos(angle) * v] for u, v in corners]]
    dt = draw(st.sampled_from([0.1, 0.2, 0.5]))
    params = RuleParams(dt=dt, horizon=draw(st.sampled_from([1.0, 3.0, 5.0])),
                        policy=draw(st.sampled_from(["paper", "graded"])))
    return Scene(ego=ego, agents=[draw(agents(i)) for i in range(n)], plan=plan,
                 drivable_area=area, params=params)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_any_finite_scene_is_answered_the_same_way_twice(scene: Scene) -> None:
    first, second = assess(scene), assess(scene)
    assert first.model_dump(exclude={"compute_ms"}) == second.model_dump(exclude={"compute_ms"})
    assert first.brake == (first.action is Action.EMERGENCY_BRAKING)
    if first.time_to_collision is not None:
        assert 0.0 <= first.time_to_collision <= scene.params.horizon + 1e-9
        assert math.isfinite(first.time_to_collision)
    assert first.trigger_times == sorted(first.trigger_times)
    if first.critical_agent_id is not None:
        assert first.critical_agent_id in {a.id for a in scene.agents}
    if scene.params.policy == "paper":
        assert first.brake == bool(first.trigger_times)
    assert first.aeb_prompt.startswith("Initial decision: ")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_scenes_built_without_validation_get_the_same_decision(scene: Scene) -> None:
    """A validated scene's agents keep their numbers once read; a scene assembled by
    `model_construct` (a plain list) is read every time, to the same decision."""
    agents = [Agent.model_construct(**dict(a)) for a in scene.agents]
    unvalidated = Scene.model_construct(**{**dict(scene), "agents": agents})
    assert type(unvalidated.agents) is list
    keys = {"compute_ms"}
    assert assess(unvalidated).model_dump(exclude=keys) == assess(scene).model_dump(exclude=keys)


far = st.floats(-1e5, 1e5, allow_nan=False)


@st.composite
def extreme_scenes(draw: st.DrawFn) -> Scene:
    """The contract's limits themselves: far coordinates, 1 ms apart plan points, top speeds."""
    steps_ms = draw(st.lists(st.sampled_from([1, 2, 500]), min_size=1, max_size=6))
    plan = [PlanPoint(t=sum(steps_ms[:k + 1]) / 1000, x=draw(far), y=draw(far))
            for k in range(len(steps_ms))]
    agents = [Agent(id=f"a{i}", category="vehicle", x=draw(far), y=draw(far),
                    heading=draw(st.floats(-100, 100)), speed=draw(st.floats(0, 100)),
                    acceleration=draw(st.floats(-50, 50)), yaw_rate=draw(st.floats(-10, 10)),
                    length=draw(st.floats(0.01, 100)), width=draw(st.floats(0.01, 100)))
              for i in range(draw(st.integers(0, 4)))]
    ego = Ego(x=draw(far), y=draw(far), heading=draw(st.floats(-100, 100)),
              speed=draw(st.floats(0, 100)), acceleration=draw(st.floats(-50, 50)),
              length=draw(st.floats(0.5, 100)), width=draw(st.floats(0.01, 100)))
    return Scene(ego=ego, agents=agents, plan=plan,
                 params=RuleParams(**draw(st.sampled_from([
                     {"dt": 0.05, "horizon": 0.01}, {"dt": 0.05, "horizon": 10.0},
                     {"dt": 0.2, "horizon": 3.0}, {"dt": 0.2, "horizon": 10.0},
                     {"dt": 1.0, "horizon": 10.0}]))))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(extreme_scenes())
def test_scenes_at_the_contracts_limits_give_finite_answers(scene: Scene) -> None:
    decision = assess(scene)  # numpy warnings are errors in the test run
    assert decision.time_to_collision is None or math.isfinite(decision.time_to_collision)
    assert all(math.isfinite(t) for t in decision.trigger_times)
    decision.model_dump_json()
