"""The ego rollout (kinematic bicycle + pure pursuit) and the agents' motion models."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rule_scenes import arc_plan, scene, straight_plan

from proto import Agent, PlanPoint, PredictedPose, RuleParams
from services.rule_aeb import RuleConfig
from services.rule_aeb.agents import rollout_agents
from services.rule_aeb.ego import rollout_ego


def test_straight_constant_speed_plan_lands_on_its_waypoints() -> None:
    config = RuleConfig(dt=0.1, horizon=3.0)
    roll = rollout_ego(scene(10.0, [], straight_plan(10.0)), config)
    for point in straight_plan(10.0):
        k = int(round(point.t / config.dt))
        assert roll.poses[k, 0] == pytest.approx(point.x, abs=1e-9)
        assert roll.poses[k, 1] == pytest.approx(point.y, abs=1e-9)
    assert np.allclose(roll.speeds, 10.0)


@pytest.mark.parametrize(("speed", "radius"), [(8.0, 30.0), (10.0, 20.0), (5.0, 12.0)])
def test_circular_arc_plan_is_followed_within_tolerance(speed: float, radius: float) -> None:
    """Stated tolerance: the centre stays within 0.25 m of the arc and within 0.5 m of each
    waypoint at its time (pure pursuit cuts the corner slightly)."""
    config = RuleConfig(dt=0.1, horizon=3.0)
    plan = arc_plan(speed, radius)
    roll = rollout_ego(scene(speed, [], plan), config)
    radial = np.hypot(roll.poses[:, 0], roll.poses[:, 1] - radius) - radius
    assert np.max(np.abs(radial)) < 0.25
    for point in plan:
        k = int(round(point.t / config.dt))
        assert math.hypot(roll.poses[k, 0] - point.x, roll.poses[k, 1] - point.y) < 0.5
    # a rigid car turns about its rear axle: the heading is the tangent there, which trails
    # the centre's polar angle by atan(half wheelbase / radius)
    centre_angle = math.atan2(roll.poses[-1, 0], radius - roll.poses[-1, 1])
    assert roll.poses[-1, 2] == pytest.approx(centre_angle - math.atan(1.45 / radius), abs=0.02)


def test_braking_plan_stops_without_reversing_and_respects_limits() -> None:
    # plan: stop from 10 m/s at 4 m/s^2 (s = 10 t - 2 t^2 until t = 2.5 s, then stand)
    plan = [PlanPoint(t=t, x=10 * min(t, 2.5) - 2 * min(t, 2.5) ** 2, y=0.0)
            for t in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)]
    config = RuleConfig(dt=0.1, horizon=3.0)
    roll = rollout_ego(scene(10.0, [], plan), config)
    assert roll.speeds.min() >= 0.0
    assert roll.speeds[-1] < 0.5
    assert roll.poses[-1, 0] == pytest.approx(12.5, abs=0.8)
    accel = np.diff(roll.speeds) / config.dt
    assert accel.min() >= -config.max_decel - 1e-9
    assert accel.max() <= config.max_accel + 1e-9


def test_impossible_plan_is_clipped_to_the_acceleration_limit() -> None:
    plan = straight_plan(30.0)  # from 5 m/s, asks for 30 m/s at once
    config = RuleConfig(dt=0.2, horizon=3.0)
    roll = rollout_ego(scene(5.0, [], plan), config)
    assert np.diff(roll.speeds).max() <= config.max_accel * config.dt + 1e-9
    assert roll.speeds[-1] == pytest.approx(5.0 + config.max_accel * 3.0, abs=1e-6)


def test_kinematic_agent_decelerates_to_a_stop_and_turns_at_its_yaw_rate() -> None:
    times = np.arange(0, 31) * 0.1
    agents = [
        Agent(id="brake", category="vehicle", x=0, y=0, heading=0, speed=6, acceleration=-3,
              length=4, width=2),
        Agent(id="turn", category="vehicle", x=0, y=0, heading=0, speed=5, yaw_rate=0.5,
              length=4, width=2),
    ]
    roll = rollout_agents(agents, times)
    # stops at 2 s after 6 m, and stays
    assert roll.poses[0, 20, 0] == pytest.approx(6.0, abs=1e-9)
    assert roll.poses[0, -1, 0] == pytest.approx(6.0, abs=1e-9)
    # a circle of radius v / w = 10 m: distance to its centre (0, 10) stays 10
    radius = np.hypot(roll.poses[1, :, 0], roll.poses[1, :, 1] - 10.0)
    assert np.allclose(radius, 10.0, atol=0.02)
    assert roll.poses[1, -1, 2] == pytest.approx(1.5)


def test_prediction_is_interpolated_then_extrapolated_at_its_last_velocity() -> None:
    times = np.arange(0, 11) * 0.5
    agent = Agent(id="p", category="pedestrian", x=0, y=0, heading=0, length=0.5, width=0.5,
                  prediction=[PredictedPose(t=1.0, x=2.0, y=0.0, heading=0.0),
                              PredictedPose(t=2.0, x=2.0, y=4.0, heading=math.pi / 2)])
    roll = rollout_agents([agent], times)
    assert roll.poses[0, 1, :2] == pytest.approx([1.0, 0.0])  # t = 0.5
    assert roll.poses[0, 3, :2] == pytest.approx([2.0, 2.0])  # t = 1.5
    assert roll.poses[0, 3, 2] == pytest.approx(math.pi / 4)
    assert roll.poses[0, 6, :2] == pytest.approx([2.0, 8.0])  # t = 3.0, 4 m/s along +y
    assert roll.poses[0, 6, 2] == pytest.approx(math.pi / 2)


def test_mixed_agents_keep_their_order() -> None:
    times = np.arange(0, 6) * 0.2
    agents = [Agent(id=str(i), category="static", x=float(i), y=0, heading=0, length=1,
                    width=1, prediction=[PredictedPose(t=1.0, x=float(i), y=1.0, heading=0)]
                    if i % 2 else None) for i in range(5)]
    roll = rollout_agents(agents, times)
    assert roll.poses[:, 0, 0] == pytest.approx([0, 1, 2, 3, 4])
    assert roll.poses[:, -1, 1] == pytest.approx([0, 1, 0, 1, 0])


def test_request_params_override_the_configuration() -> None:
    config = RuleConfig().with_params(RuleParams(dt=0.1, horizon=2.0, policy="paper"))
    assert (config.dt, config.horizon, config.policy, config.n_steps) == (0.1, 2.0, "paper", 20)


def test_a_prediction_across_plus_minus_pi_turns_the_short_way() -> None:
    """Headings 3.0 then -3.0 rad are 0.28 rad apart through pi, not 6 rad through 0."""
    times = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    agent = Agent(id="u", category="vehicle", x=0, y=0, heading=3.0, length=4, width=2,
                  prediction=[PredictedPose(t=1.0, x=-1.0, y=0.0, heading=-3.0),
                              PredictedPose(t=2.0, x=-2.0, y=0.0, heading=3.0)])
    heading = rollout_agents([agent], times).poses[0, :, 2]
    turn = 2 * math.pi - 6.0
    assert heading == pytest.approx([3.0, 3.0 + turn / 2, 3.0 + turn, 3.0 + turn / 2, 3.0])


def test_predictions_with_different_time_stamps_each_follow_their_own() -> None:
    """Agents whose predictions differ in length and time stamps (grouped by stamps) move
    as each would alone."""
    times = np.arange(0, 16) * 0.2
    agents = [Agent(id=str(i), category="vehicle", x=0.0, y=3.0 * i, heading=0.0, speed=5.0,
                    length=4, width=2, prediction=[
                        PredictedPose(t=step * k, x=(5.0 + i) * step * k, y=3.0 * i + 0.1 * k,
                                      heading=0.05 * k) for k in range(1, count + 1)])
              for i, (step, count) in enumerate([(0.5, 6), (1.0, 3), (0.5, 6), (0.3, 2)])]
    together = rollout_agents(agents, times).poses
    for i, agent in enumerate(agents):
        assert together[i] == pytest.approx(rollout_agents([agent], times).poses[0], abs=1e-12)
    # agent 1: at t = 1.4 between its knots at 1.0 (x = 6) and 2.0 (x = 12)
    assert together[1, 7, 0] == pytest.approx(6.0 + 0.4 * 6.0)
