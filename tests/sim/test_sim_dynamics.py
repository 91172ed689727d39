"""Vehicle dynamics and car following, with no world or renderer."""

from __future__ import annotations

import math

import pytest

from sim.world import BicycleParams, BicycleState, KinematicBicycle, braking_distance, idm_accel

DT = 0.05


def _stop(params: BicycleParams, speed: float, decel_cmd: float) -> float:
    car = KinematicBicycle(params, BicycleState(speed=speed), DT)
    steps = 0
    while car.state.speed > 0.0:
        car.step(decel_cmd, 0.0)
        steps += 1
        assert steps < 10_000
    return car.state.x


@pytest.mark.parametrize("kmh", [10, 30, 50, 80, 120])
@pytest.mark.parametrize("decel", [3.0, 6.0, 9.0])
def test_braking_distance_is_v2_over_2a_within_a_step(kmh: float, decel: float) -> None:
    v = kmh / 3.6
    ideal = BicycleParams(actuation_delay=0.0, max_jerk=1e9)
    dist = _stop(ideal, v, -decel)
    assert dist == pytest.approx(v * v / (2 * decel), abs=v * DT)


def test_friction_limits_braking_to_about_9_ms2() -> None:
    p = BicycleParams(actuation_delay=0.0, max_jerk=1e9)
    v = 50 / 3.6
    assert p.max_decel == pytest.approx(9.0, abs=0.1)
    assert _stop(p, v, -30.0) == pytest.approx(v * v / (2 * p.max_decel), abs=v * DT)


def test_delay_and_jerk_lengthen_the_stop_by_their_reaction_distance() -> None:
    v, p = 50 / 3.6, BicycleParams()  # 0.1 s delay, 40 m/s^3 jerk
    ramp = p.max_decel / p.max_jerk  # [s] to build full braking
    expected = braking_distance(v, p.max_decel, p.actuation_delay + ramp / 2)
    assert _stop(p, v, -p.max_decel) == pytest.approx(expected, abs=2 * v * DT)


def test_actuation_delay_holds_the_old_command() -> None:
    car = KinematicBicycle(BicycleParams(actuation_delay=0.2), BicycleState(speed=10.0), DT)
    for _ in range(4):  # 0.2 s: nothing actuated yet
        car.step(-9.0, 0.0)
        assert car.state.accel == 0.0
    car.step(-9.0, 0.0)
    assert car.state.accel < 0.0


def test_jerk_limit_ramps_the_deceleration() -> None:
    p = BicycleParams(actuation_delay=0.0, max_jerk=20.0)
    car = KinematicBicycle(p, BicycleState(speed=20.0), DT)
    car.step(-9.0, 0.0)
    assert car.state.accel == pytest.approx(-20.0 * DT)


def test_no_reverse_and_steering_turns_left() -> None:
    car = KinematicBicycle(BicycleParams(actuation_delay=0.0), BicycleState(speed=1.0), DT)
    for _ in range(40):
        car.step(-9.0, 0.0)
    assert car.state.speed == 0.0
    turner = KinematicBicycle(BicycleParams(actuation_delay=0.0), BicycleState(speed=10.0), DT)
    for _ in range(40):
        turner.step(0.0, 0.2)
    assert turner.state.heading > 0.1 and turner.state.y > 0.0
    assert math.isfinite(turner.state.x)


def test_idm_free_road_and_close_lead() -> None:
    assert idm_accel(10.0, 20.0, None, 0.0) > 0.0
    assert idm_accel(20.0, 20.0, None, 0.0) == pytest.approx(0.0, abs=1e-9)
    assert idm_accel(15.0, 20.0, 5.0, 0.0) < -3.0  # stopped car 5 m ahead
    equilibrium = 2.0 + 10.0 * 1.5  # s0 + v T, same speeds, no free-road term at v0 >> v
    assert idm_accel(10.0, 100.0, equilibrium, 10.0) == pytest.approx(0.0, abs=0.01)
