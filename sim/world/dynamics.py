"""Ego vehicle dynamics: a kinematic bicycle with actuation delay, a jerk limit and friction.

Pure of any world: `KinematicBicycle.step(dt, accel_cmd, steer_cmd)` advances one state.
The reference point is the box centre (HighwayEnv's `vehicle/kinematics.py` convention),
slip angle beta = atan(lr / wheelbase * tan(steer)) with lr = wheelbase / 2.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["BicycleParams", "BicycleState", "KinematicBicycle", "braking_distance"]

G = 9.81  # [m/s^2]


class BicycleParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    length: float = Field(4.9, gt=0, description="[m] box length")
    width: float = Field(1.9, gt=0, description="[m] box width")
    wheelbase: float = Field(2.9, gt=0, description="[m]")
    max_accel: float = Field(3.0, gt=0, description="[m/s^2] engine limit")
    friction: float = Field(0.92, gt=0, description="[-] tyre-road mu; dry asphalt, ~ -9 m/s^2")
    max_jerk: float = Field(40.0, gt=0,
                            description="[m/s^3] brake build-up: full braking in ~0.25 s")
    actuation_delay: float = Field(0.1, ge=0, description="[s] command to actuator (brake system)")
    max_steer: float = Field(0.6, gt=0, description="[rad] steering lock, ~35 deg")
    max_steer_rate: float = Field(1.0, gt=0, description="[rad/s]")

    @property
    def max_decel(self) -> float:
        """[m/s^2] friction-limited deceleration (mu g)."""
        return self.friction * G


@dataclass(frozen=True)
class BicycleState:
    x: float = 0.0  # [m] box centre
    y: float = 0.0  # [m]
    heading: float = 0.0  # [rad] counter-clockwise from +x
    speed: float = 0.0  # [m/s] >= 0 (no reverse)
    accel: float = 0.0  # [m/s^2] the actuated longitudinal acceleration
    steer: float = 0.0  # [rad] the actuated front-wheel angle


def braking_distance(speed: float, decel: float, delay: float = 0.0) -> float:
    """[m] distance to stop from `speed` [m/s] at constant `decel` [m/s^2] after `delay` [s]."""
    return speed * delay + speed * speed / (2.0 * decel)


class KinematicBicycle:
    """Kinematic bicycle; commands pass a delay line, then jerk, rate and friction limits."""

    def __init__(self, params: BicycleParams | None = None, state: BicycleState | None = None,
                 dt: float = 0.05) -> None:
        self.params = params or BicycleParams()
        self.state = state or BicycleState()
        self.dt = dt
        n_delay = int(round(self.params.actuation_delay / dt))
        # commands waiting for the actuators, oldest first: (accel [m/s^2], steer [rad])
        self._queue: deque[tuple[float, float]] = deque(
            [(self.state.accel, self.state.steer)] * n_delay)

    def step(self, accel_cmd: float, steer_cmd: float) -> BicycleState:
        """Advance by `dt` under the commands [m/s^2], [rad]; returns the new state."""
        p, s, dt = self.params, self.state, self.dt
        self._queue.append((accel_cmd, steer_cmd))
        accel_target, steer_target = self._queue.popleft()

        max_dsteer = p.max_steer_rate * dt
        steer = s.steer + min(max(steer_target - s.steer, -max_dsteer), max_dsteer)
        steer = min(max(steer, -p.max_steer), p.max_steer)
        beta = math.atan(0.5 * math.tan(steer))  # lr / wheelbase = 1/2
        lat_accel = s.speed * s.speed * math.sin(beta) / (0.5 * p.wheelbase)  # [m/s^2]
        # friction circle: longitudinal capacity left after the lateral demand
        long_cap = math.sqrt(max(p.max_decel ** 2 - lat_accel ** 2, 0.0))
        accel_target = min(max(accel_target, -long_cap), min(p.max_accel, long_cap))
        max_da = p.max_jerk * dt
        accel = s.accel + min(max(accel_target - s.accel, -max_da), max_da)

        if s.speed + accel * dt < 0.0:  # stops within this step: exact stopping distance
            dist = s.speed * s.speed / (2.0 * -accel) if accel < 0 else 0.0
            speed = 0.0
        else:
            dist = s.speed * dt + 0.5 * accel * dt * dt
            speed = s.speed + accel * dt
        heading = s.heading + s.speed / (0.5 * p.wheelbase) * math.sin(beta) * dt
        mid = s.heading + 0.5 * (heading - s.heading)
        self.state = replace(
            s, x=s.x + dist * math.cos(mid + beta), y=s.y + dist * math.sin(mid + beta),
            heading=heading, speed=speed, accel=accel, steer=steer)
        return self.state
