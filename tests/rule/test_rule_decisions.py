"""Decisions on analytic scenes worked out by hand, the paper policy, the drivable area."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rule_scenes import (
    CONTRACT_CONTACT_TIME,
    CONTRACT_EXAMPLE,
    arc_plan,
    scene,
    straight_plan,
    vehicle,
)

from proto import Action, Agent, Ego, PlanPoint, RuleParams, Scene
from services.rule_aeb import RuleConfig, assess
from services.rule_aeb.ego import rollout_ego

TOL = 0.2 / 16 + 1e-9  # contact times are refined to dt / 16


def test_contract_example_brakes_for_the_stopped_car_at_the_hand_computed_time() -> None:
    decision = assess(Scene.model_validate(CONTRACT_EXAMPLE))
    assert decision.action is Action.EMERGENCY_BRAKING and decision.brake
    assert decision.critical_agent_id == "veh-7"
    assert decision.time_to_collision == pytest.approx(CONTRACT_CONTACT_TIME, abs=TOL)
    assert decision.reason.rule == "collision"
    assert decision.trigger_times[0] < decision.time_to_collision  # TTC_t fired before contact
    assert decision.aeb_prompt == ("Initial decision: A collision with the black vehicle ahead "
                                   "is expected in 1.0 seconds, and I decide to brake.")


@pytest.mark.parametrize("gap", [8.0, 15.0, 25.0])
def test_stopped_car_contact_time_matches_gap_over_speed(gap: float) -> None:
    speed = 10.0
    car_x = 2.45 + gap + 2.25
    decision = assess(scene(speed, [vehicle("car", car_x, 0.0)]))
    expected = gap / speed
    if expected <= 3.0:
        assert decision.time_to_collision == pytest.approx(expected, abs=TOL)
    action = (Action.EMERGENCY_BRAKING if expected <= 2.0 else Action.EARLY_WARNING)
    assert decision.action is action


def test_same_speed_lead_is_normal() -> None:
    decision = assess(scene(10.0, [vehicle("lead", 12.0, 0.0, speed=10.0)]))
    assert decision.action is Action.NORMAL
    assert decision.time_to_collision is None and decision.critical_agent_id is None
    assert decision.trigger_times == []
    assert decision.aeb_prompt == ("Initial decision: No collision is expected within the next "
                                   "3.0 seconds, and I decide not to brake.")


def test_slower_lead_closing_in_is_seen_before_contact() -> None:
    # lead 10 m ahead (bumper to bumper) at 4 m/s, ego 10 m/s: contact at 10 / 6 = 1.67 s
    decision = assess(scene(10.0, [vehicle("lead", 2.45 + 10 + 2.25, 0.0, speed=4.0)]))
    assert decision.time_to_collision == pytest.approx(10 / 6, abs=TOL)
    assert decision.action is Action.EMERGENCY_BRAKING


def test_stopped_car_in_the_adjacent_lane_is_normal() -> None:
    decision = assess(scene(15.0, [vehicle("parked", 20.0, 3.5)]))
    assert decision.action is Action.NORMAL and decision.time_to_collision is None


def test_crossing_pedestrian() -> None:
    """Pedestrian 0.6 m square at x = 20 walking +y at 1.5 m/s from y = -4.5. The ego's front
    reaches x = 19.7 at 1.725 s and its rear leaves x = 20.3 at 2.275 s; the pedestrian
    enters the ego's lane |y| <= 0.95 at (4.5 - 0.3 - 0.95) / 1.5 = 2.1667 s."""
    ped = Agent(id="ped", category="pedestrian", x=20.0, y=-4.5, heading=math.pi / 2,
                speed=1.5, length=0.6, width=0.6)
    decision = assess(scene(10.0, [ped]))
    assert decision.time_to_collision == pytest.approx(3.25 / 1.5, abs=TOL)
    assert decision.critical_agent_id == "ped"
    assert decision.action is Action.EARLY_WARNING  # 2.17 s > the 2.0 s emergency time
    assert "pedestrian ahead is possible in 2.2 seconds" in decision.aeb_prompt
    sooner = assess(scene(10.0, [ped.model_copy(update={"x": 15.0, "y": -3.0})]))
    # front reaches 14.7 at 1.225 s; lane entered at (3 - 1.25) / 1.5 = 1.1667 s
    assert sooner.time_to_collision == pytest.approx(1.225, abs=TOL)
    assert sooner.action is Action.EMERGENCY_BRAKING
    # a pedestrian that has not yet reached the lane when the ego has passed is missed
    late = assess(scene(10.0, [ped.model_copy(update={"y": -8.0})]))
    assert late.time_to_collision is None


def test_curved_plan_passes_a_car_a_straight_projection_would_hit() -> None:
    """Left turn of radius 20 m at 10 m/s; a car parked 25 m straight ahead. A straight
    constant-velocity projection over the horizon would hit it at (25 - 4.7) / 10 = 2.03 s."""
    plan = arc_plan(10.0, 20.0)
    decision = assess(scene(10.0, [vehicle("ahead", 25.0, 0.0)], plan))
    straight = assess(scene(10.0, [vehicle("ahead", 25.0, 0.0)], straight_plan(10.0)))
    assert straight.time_to_collision == pytest.approx(2.03, abs=TOL)
    assert decision.time_to_collision is None
    assert decision.action is Action.NORMAL


def test_curved_plan_hits_a_car_parked_on_the_arc_that_a_straight_projection_misses() -> None:
    radius, speed, angle = 20.0, 10.0, math.pi / 3
    car = vehicle("on-arc", radius * math.sin(angle), radius * (1 - math.cos(angle)),
                  heading=angle)
    decision = assess(scene(speed, [car], arc_plan(speed, radius)))
    straight = assess(scene(speed, [car], straight_plan(speed)))
    assert straight.time_to_collision is None
    # the centres meet after the arc 20 pi / 3 = 20.9 m; contact about 4.7 m earlier
    assert decision.time_to_collision == pytest.approx((radius * angle - 4.7) / speed, abs=0.25)
    assert decision.critical_agent_id == "on-arc"
    assert decision.action is Action.EMERGENCY_BRAKING


def test_paper_policy_brakes_on_any_trigger_where_graded_warns() -> None:
    far = scene(10.0, [vehicle("car", 2.45 + 27 + 2.25, 0.0)])  # contact at 2.7 s
    graded, paper = assess(far), assess(far.model_copy(update={"params": RuleParams(
        policy="paper")}))
    assert graded.action is Action.EARLY_WARNING and not graded.brake
    assert paper.action is Action.EMERGENCY_BRAKING and paper.brake
    assert paper.trigger_times == graded.trigger_times and paper.policy == "paper"
    # Algorithm 1: TTC_t below the threshold triggers before contact at 2.7 s. TTC_t is
    # resolved to dt (the offsets 0.2 ... 0.8 s lie below 0.95 s): at t = 2.0 s the 0.7 s
    # still to go is caught by the 0.8 s offset; at 1.8 s the 0.9 s is not.
    assert paper.trigger_times[0] == pytest.approx(2.0)
    empty = assess(scene(10.0, [], params=RuleParams(policy="paper")))
    assert empty.action is Action.NORMAL and empty.trigger_times == []


def test_ttc_threshold_is_algorithm_1_t_threshold() -> None:
    far = scene(10.0, [vehicle("car", 2.45 + 27 + 2.25, 0.0)])
    low = assess(far, RuleConfig(policy="paper", ttc_threshold=0.3, warning_ttc=0.3))
    # with a 0.3 s threshold only the 0.2 s offset is left: 2.6 s is the first trigger
    assert low.trigger_times[0] == pytest.approx(2.6)


def test_warning_ttc_alone_gives_an_early_warning_within_the_warning_horizon() -> None:
    """Ego 10 m/s, car stopped 40 m ahead: no contact in 3 s along the plan, but at t = 3.0 s
    the projection meets it (35.3 m gap, 30 m covered, 5.3 m to go: TTC_3.0 = 0.6 s), an
    infraction 3.6 s ahead: a warning once the warning horizon reaches it, beyond the
    default 3.0 s horizon not. (TTC_t alone warning within 3.0 s: the curve below.)"""
    car = scene(10.0, [vehicle("car", 2.45 + 35.3 + 2.25, 0.0)])
    decision = assess(car, RuleConfig(warning_horizon_s=4.0))
    assert decision.time_to_collision is None
    assert decision.action is Action.EARLY_WARNING
    assert decision.reason.rule in ("ttc", "warning_ttc")
    assert decision.reason.infraction_time == pytest.approx(3.6)
    assert assess(car).action is Action.NORMAL
    quiet = assess(scene(10.0, [vehicle("car", 2.45 + 60 + 2.25, 0.0)]),
                   RuleConfig(warning_horizon_s=4.0))
    assert quiet.action is Action.NORMAL


def test_rear_end_from_behind_does_not_trigger() -> None:
    chaser = vehicle("chaser", -8.0, 0.0, speed=20.0)
    decision = assess(scene(5.0, [chaser]))
    assert decision.action is Action.NORMAL and decision.time_to_collision is None


def test_already_overlapping_is_contact_now() -> None:
    decision = assess(scene(5.0, [vehicle("touch", 4.0, 0.0)]))
    assert decision.time_to_collision == 0.0 and decision.action is Action.EMERGENCY_BRAKING
    assert "is expected now" in decision.aeb_prompt


@pytest.mark.parametrize("heading", [-2.0, -2.5, 2.7, 3.0, 4.0, 0.0])
def test_an_agent_centred_on_the_ego_is_contact_now_whatever_the_heading(heading: float) -> None:
    # no bearing at all: never "from behind" (signed zeros once made it pi for some headings)
    c, s = math.cos(heading), math.sin(heading)
    plan = [PlanPoint(t=0.5 * k, x=5.0 * k * c, y=5.0 * k * s) for k in range(1, 7)]
    sc = Scene(ego=Ego(heading=heading, speed=10.0, length=4.9, width=1.9), plan=plan,
               agents=[Agent(id="on-top", category="vehicle", x=0.0, y=0.0, heading=heading,
                             speed=10.0, length=4.0, width=1.8)])
    decision = assess(sc)
    assert decision.action is Action.EMERGENCY_BRAKING and decision.reason.rule == "collision"
    assert decision.time_to_collision == 0.0 and decision.critical_agent_id == "on-top"


@pytest.mark.parametrize("heading", [0.7722141235584434, 0.3, 1.9, -2.2, 3.1])
def test_boxes_touching_corner_to_corner_are_a_collision(heading: float) -> None:
    # two 4 x 3 boxes, the agent's centre at (4, 3) in the ego's frame: one corner in common
    c, s = math.cos(heading), math.sin(heading)
    x0, y0 = 48.35739785214588, 59.03871311313932
    agent = Agent(id="corner", category="static", x=x0 + 4 * c - 3 * s, y=y0 + 4 * s + 3 * c,
                  heading=heading, length=4.0, width=3.0)
    sc = Scene(ego=Ego(x=x0, y=y0, heading=heading, speed=0.0, length=4.0, width=3.0,
                       wheelbase=2.0), plan=[PlanPoint(t=0.2, x=x0, y=y0)],
               agents=[agent], params=RuleParams(dt=0.2, horizon=0.2))
    decision = assess(sc)
    assert decision.reason.rule == "collision" and decision.time_to_collision == 0.0


def _annulus_road(radius: float, half_width: float) -> list[list[list[float]]]:
    angles = np.linspace(-0.3, math.pi, 60)
    outer = [[(radius + half_width) * math.sin(a), radius - (radius + half_width) * math.cos(a)]
             for a in angles]
    inner = [[(radius - half_width) * math.sin(a), radius - (radius - half_width) * math.cos(a)]
             for a in angles[::-1]]
    return [outer + inner]


def test_drivable_area_silences_ttc_for_cars_parked_off_the_road_on_a_curve() -> None:
    """On a left curve the constant-velocity projection from a mid-curve step runs off the
    road; a car parked there is not on the plan's path and must not trigger TTC_t."""
    radius, speed = 20.0, 10.0
    plan = arc_plan(speed, radius)
    config = RuleConfig()
    roll = rollout_ego(scene(speed, [], plan), config)
    k = 5  # t = 1.0 s
    x, y, h = roll.poses[k]
    ahead = speed * 0.8 + 4.7  # the projection would touch it 0.8 s later, 4 m off the arc
    car = vehicle("parked", x + ahead * math.cos(h), y + ahead * math.sin(h), heading=h)
    without_area = assess(scene(speed, [car], plan))
    assert without_area.time_to_collision is None  # the plan itself misses it
    assert without_area.action is not Action.NORMAL
    assert without_area.reason.rule in ("ttc", "warning_ttc")
    road = _annulus_road(radius, 1.6)
    with_area = assess(scene(speed, [car], plan, drivable_area=road))
    assert with_area.action is Action.NORMAL
    assert with_area.drivable_area_exit_time is None


def test_leaving_the_drivable_area_is_reported_and_optionally_a_trigger() -> None:
    lane = [[[-10.0, -2.0], [12.0, -2.0], [12.0, 2.0], [-10.0, 2.0]]]  # ends at x = 12
    decision = assess(scene(10.0, [], drivable_area=lane))
    # the front (x + 2.45) passes 12 between 0.8 and 1.0 s; the footprint at 1.0 s is out
    assert decision.drivable_area_exit_time == pytest.approx(1.0)
    assert decision.action is Action.NORMAL
    strict = assess(scene(10.0, [], drivable_area=lane,
                          params=RuleParams(brake_on_drivable_area_exit=True)))
    assert strict.action is Action.EMERGENCY_BRAKING and strict.reason.rule == "drivable_area"
    assert strict.critical_agent_id is None
    assert "leaves the drivable area in 1.0 seconds" in strict.aeb_prompt


def test_earliest_agent_is_critical_and_ties_keep_request_order() -> None:
    near, far = vehicle("near", 14.0, 0.0), vehicle("far", 25.0, 0.0)
    assert assess(scene(10.0, [far, near])).critical_agent_id == "near"
    twin_a, twin_b = vehicle("a", 14.0, 0.5), vehicle("b", 14.0, -0.5)
    assert assess(scene(10.0, [twin_a, twin_b])).critical_agent_id == "a"
    assert assess(scene(10.0, [twin_b, twin_a])).critical_agent_id == "b"


def _triggers(sc: Scene, config: RuleConfig):  # noqa: ANN202
    from services.rule_aeb import triggers
    from services.rule_aeb.agents import pack_agents, rollout_table
    from services.rule_aeb.ego import time_grid

    ego = rollout_ego(sc, config)
    grid = time_grid(len(ego.times) - 1 + triggers.n_offsets(config), config.dt)
    roll = rollout_table(pack_agents(sc.agents), np.arange(len(sc.agents)), grid)
    return triggers.evaluate_triggers(ego, triggers.sweep_ego(ego, config), roll, config, None)


def test_a_stopped_ego_has_no_ttc_only_the_collision_itself() -> None:
    """TTC_t projects a moving ego only: standing, an oncoming car is a collision when it
    arrives (fronts 15.3 m apart at 10 m/s: 1.53 s), never a TTC trigger before it."""
    oncoming = vehicle("oncoming", 20.0, 0.0, heading=math.pi, speed=10.0)
    standing = scene(0.0, [oncoming], plan=straight_plan(0.0))
    trig = _triggers(standing, RuleConfig())
    assert np.isinf(trig.ttc).all() and trig.collision.any()
    decision = assess(standing)
    assert decision.reason.rule == "collision" and decision.critical_agent_id == "oncoming"
    assert decision.time_to_collision == pytest.approx(1.53, abs=TOL)
    # creeping at 1 m/s the ego is projected, and TTC_t sees the car coming
    assert np.isfinite(_triggers(scene(1.0, [oncoming]), RuleConfig()).ttc).any()


def test_a_rear_angle_of_180_degrees_leaves_no_agent_behind() -> None:
    chaser = vehicle("chaser", -8.0, 0.0, speed=20.0)  # 3.3 m behind, closing at 15 m/s
    decision = assess(scene(5.0, [chaser]), RuleConfig(rear_angle_deg=180.0))
    assert decision.action is Action.EMERGENCY_BRAKING and decision.critical_agent_id == "chaser"
    assert decision.time_to_collision == pytest.approx(3.3 / 15.0, abs=TOL)


@pytest.mark.parametrize("with_edges", [False, True])
def test_the_off_road_filter_builds_hulls_only_for_agents_centred_off_the_area(
        monkeypatch: pytest.MonkeyPatch, with_edges: bool) -> None:
    """`_offroad` on three agents over a 10 x 4 m road: one centred on it (never off-road,
    no hull built), one parked beside it (off-road), one beside it now that drives onto it
    (not off-road: its hull meets the road). Given the road's convex edges, an agent
    centred well inside it needs no shapely call at all."""
    import numpy as np
    import shapely

    from services.rule_aeb import triggers
    from services.rule_aeb.agents import AgentRollout
    from services.rule_aeb.geometry import convex_edges

    ring = [[0.0, -2.0], [10.0, -2.0], [10.0, 2.0], [0.0, 2.0]]
    road = shapely.polygons(ring)
    edges = convex_edges(ring) if with_edges else None
    t = np.linspace(0.0, 2.0, 5)[:, None]  # (n_times, 1)
    where = np.hstack([np.full(t.shape, 5.0 + 0.0j), np.full(t.shape, 5.0 + 8.0j),
                       5.0 + (8.0 - 4.0 * t) * 1j])  # (n_times, 3) complex centres
    agents = AgentRollout(where, np.zeros(where.shape), np.array([[4.0, 2.0]] * 3))
    built: list[int] = []
    real_hull = shapely.convex_hull
    monkeypatch.setattr(shapely, "convex_hull",
                        lambda points: built.append(len(points)) or real_hull(points))
    located: list[int] = []
    real_contains = shapely.contains_xy
    monkeypatch.setattr(shapely, "contains_xy",
                        lambda area, x, y: located.append(len(x)) or real_contains(area, x, y))
    assert triggers._offroad(agents, np.array([0, 1, 2]), road, edges).tolist() == [
        False, True, False]
    assert built == [2]  # the hulls of the two agents centred off the road, in one call
    assert triggers._offroad(agents, np.array([0]), road, edges).tolist() == [False]
    assert built == [2]  # no hull for an agent centred on the road
    assert located == ([3] if with_edges else [3, 1])
