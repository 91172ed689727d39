"""Other road users and objects, each moved by a small behaviour with `step(actor, world, dt)`.

Behaviours: `Static` (parked cars, trucks, occluders), `ScriptedSpeed` (constant speed along
the heading with timed speed changes, e.g. the Euro NCAP CCRb target's braking), `PathFollower`
(pedestrians and cyclists on a polyline from a start time) and `IDMDriver` (car following in
a lane, stops at a red light).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .idm import IDMParams, idm_accel

if TYPE_CHECKING:
    from .world import World

__all__ = ["COLORS", "Actor", "ActorState", "Behaviour", "IDMDriver", "PathFollower",
           "ScriptedSpeed", "SpeedEvent", "Static"]

# paint colours by name: the name goes into the AEB-Prompt, the RGB into the renderer
COLORS: dict[str, tuple[int, int, int]] = {
    "white": (236, 236, 232), "black": (34, 34, 38), "silver": (170, 172, 178),
    "red": (190, 30, 35), "blue": (35, 70, 170), "yellow": (230, 190, 40),
    "green": (40, 130, 60), "orange": (235, 120, 30), "grey": (110, 110, 115),
}
BRAKE_LIGHT_DECEL = 0.5  # [m/s^2] deceleration above which brake lights are lit


@dataclass(frozen=True)
class ActorState:
    """An immutable copy of an actor at one instant (for perception, rendering, logs)."""

    id: str
    category: str  # proto.Category value: vehicle, pedestrian, cyclist, static
    label: str  # car, truck, parked car, adult, child, bicycle
    x: float  # [m] box centre
    y: float
    heading: float  # [rad]
    speed: float  # [m/s]
    accel: float  # [m/s^2]
    length: float  # [m]
    width: float
    height: float
    color: str  # a name of COLORS
    advert: str | None = None  # printed on the side: "face" (the paper's case b), "poster"
    brake_light: bool = False
    occludes: bool = True  # blocks line of sight (vehicles, static objects)

    def __deepcopy__(self, memo: dict) -> ActorState:
        return self  # immutable: a copy of a world may share it

    @property
    def velocity(self) -> tuple[float, float]:
        return self.speed * math.cos(self.heading), self.speed * math.sin(self.heading)

    def corners(self) -> np.ndarray:
        """(4, 2) corners, counter-clockwise from rear right."""
        return box_corners(self.x, self.y, self.heading, self.length, self.width)


def box_corners(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(heading), math.sin(heading)
    hl, hw = length / 2, width / 2
    local = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])  # (4, 2)
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([x, y])


class Behaviour(Protocol):
    def step(self, actor: Actor, world: World, dt: float) -> None: ...


@dataclass
class Actor:
    id: str
    category: str
    label: str
    x: float
    y: float
    heading: float
    length: float
    width: float
    height: float
    color: str
    behaviour: Behaviour
    speed: float = 0.0
    accel: float = 0.0
    advert: str | None = None
    occludes: bool = True
    brake_hold: bool = False  # standing on the brake (lights lit while stopped)

    def state(self) -> ActorState:
        lit = self.accel < -BRAKE_LIGHT_DECEL or (self.brake_hold and self.speed < 0.05)
        return ActorState(self.id, self.category, self.label, self.x, self.y, self.heading,
                          self.speed, self.accel, self.length, self.width, self.height,
                          self.color, self.advert, lit, self.occludes)

    def advance(self, dt: float) -> None:
        """Move along the heading under `accel`, never reversing."""
        v1 = max(0.0, self.speed + self.accel * dt)
        dist = 0.5 * (self.speed + v1) * dt
        self.x += dist * math.cos(self.heading)
        self.y += dist * math.sin(self.heading)
        self.speed = v1


class Static:
    def step(self, actor: Actor, world: World, dt: float) -> None:
        actor.speed, actor.accel = 0.0, 0.0


@dataclass(frozen=True)
class SpeedEvent:
    t: float  # [s] world time it starts
    accel: float  # [m/s^2] applied until target_speed is reached
    target_speed: float  # [m/s]


@dataclass
class ScriptedSpeed:
    """Constant speed along the heading; `events` change it at given times."""

    events: tuple[SpeedEvent, ...] = ()

    def step(self, actor: Actor, world: World, dt: float) -> None:
        actor.accel = 0.0
        for ev in self.events:
            if world.t >= ev.t and abs(actor.speed - ev.target_speed) > 1e-6:
                a = ev.accel
                if (a < 0 and actor.speed + a * dt < ev.target_speed) or (
                        a > 0 and actor.speed + a * dt > ev.target_speed):
                    a = (ev.target_speed - actor.speed) / dt
                actor.accel = a
                actor.brake_hold = ev.target_speed == 0.0
        actor.advance(dt)


@dataclass
class PathFollower:
    """Walks (or rides) along `points` (n, 2) at `speed` [m/s] from `t_start` [s]; then stops."""

    points: np.ndarray
    speed: float
    t_start: float = 0.0
    _seg: int = field(default=0, init=False)

    def step(self, actor: Actor, world: World, dt: float) -> None:
        if world.t < self.t_start or self._seg >= len(self.points) - 1:
            actor.speed, actor.accel = 0.0, 0.0
            return
        remaining = self.speed * dt
        actor.speed = self.speed
        while remaining > 1e-9 and self._seg < len(self.points) - 1:
            target = self.points[self._seg + 1]
            dx, dy = target[0] - actor.x, target[1] - actor.y
            d = math.hypot(dx, dy)
            if d <= remaining:
                actor.x, actor.y = float(target[0]), float(target[1])
                remaining -= d
                self._seg += 1
            else:
                actor.heading = math.atan2(dy, dx)
                actor.x += remaining * dx / d
                actor.y += remaining * dy / d
                remaining = 0.0


@dataclass
class IDMDriver:
    """Car following in its lane (+x or -x) with the IDM; treats a red light as a stopped lead."""

    desired_speed: float  # [m/s]
    params: IDMParams = field(default_factory=IDMParams)

    def step(self, actor: Actor, world: World, dt: float) -> None:
        direction = 1.0 if math.cos(actor.heading) >= 0 else -1.0
        gap, lead_speed = None, 0.0
        front = actor.x + direction * actor.length / 2
        for other in world.obstacles_for(actor):
            if abs(other.y - actor.y) > (other.width + actor.width) / 2:
                continue
            d = (other.x - other.length / 2 * direction - front) * direction
            if d > -0.5 and (gap is None or d < gap):
                gap = max(d, 0.0)
                lead_speed = other.speed * max(0.0, math.cos(other.heading - actor.heading))
        light = world.road.light_for_ego()
        if direction > 0 and light is not None and light.state_at(world.t) != "green":
            d = light.stop_line_x - front
            if 0.0 < d < 60.0 and (gap is None or d < gap):
                gap, lead_speed = d, 0.0
        actor.accel = max(-6.0, idm_accel(actor.speed, self.desired_speed, gap, lead_speed,
                                          self.params))
        actor.advance(dt)
        actor.brake_hold = actor.speed < 0.1 and gap is not None
