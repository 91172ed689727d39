"""The world: road, ego, actors and the clock, advanced by `step(accel_cmd, steer_cmd)`."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import shapely

from .actors import Actor, ActorState, box_corners
from .dynamics import BicycleParams, BicycleState, KinematicBicycle
from .road import Road

__all__ = ["Collision", "EgoState", "Snapshot", "World"]


@dataclass(frozen=True)
class EgoState:
    x: float
    y: float
    heading: float
    speed: float  # [m/s]
    accel: float  # [m/s^2]
    steer: float  # [rad]
    length: float
    width: float
    wheelbase: float

    def __deepcopy__(self, memo: dict) -> EgoState:
        return self  # immutable: a copy of a world may share it

    @classmethod
    def of(cls, s: BicycleState, p: BicycleParams) -> EgoState:
        return cls(s.x, s.y, s.heading, s.speed, s.accel, s.steer, p.length, p.width,
                   p.wheelbase)

    def corners(self):  # (4, 2)
        return box_corners(self.x, self.y, self.heading, self.length, self.width)

    @property
    def front(self) -> tuple[float, float]:
        """[m] centre of the front bumper."""
        return (self.x + self.length / 2 * math.cos(self.heading),
                self.y + self.length / 2 * math.sin(self.heading))


@dataclass(frozen=True)
class Snapshot:
    t: float  # [s]
    ego: EgoState
    actors: tuple[ActorState, ...]
    lights: dict[str, str]

    def __deepcopy__(self, memo: dict) -> Snapshot:
        return self  # never changed once taken: a copy of a world may share it


@dataclass(frozen=True)
class Collision:
    t: float
    actor_id: str
    category: str
    label: str
    ego_speed: float  # [m/s]
    relative_speed: float  # [m/s] ego minus actor velocity along the ego heading, >= 0
    ego_x: float


class World:
    def __init__(self, road: Road, ego: KinematicBicycle, actors: list[Actor]) -> None:
        self.road = road
        self.ego = ego
        self.actors = actors
        self.dt = ego.dt
        self.t = 0.0
        self.collision: Collision | None = None

    @property
    def ego_state(self) -> EgoState:
        return EgoState.of(self.ego.state, self.ego.params)

    def obstacles_for(self, actor: Actor) -> Iterator[ActorState | EgoState]:
        """Everything another actor may have to follow: the ego and the other actors."""
        yield self.ego_state
        for other in self.actors:
            if other is not actor and other.category != "pedestrian":
                yield other.state()

    def snapshot(self) -> Snapshot:
        lights = {lt.id: lt.state_at(self.t) for lt in self.road.lights}
        return Snapshot(self.t, self.ego_state, tuple(a.state() for a in self.actors), lights)

    def step(self, accel_cmd: float, steer_cmd: float) -> None:
        for actor in self.actors:
            actor.behaviour.step(actor, self, self.dt)
        self.ego.step(accel_cmd, steer_cmd)
        self.t = round(self.t + self.dt, 9)
        if self.collision is None:
            self.collision = self._check_collision()

    def _check_collision(self) -> Collision | None:
        ego = self.ego_state
        ego_poly = shapely.Polygon(ego.corners())
        reach = math.hypot(ego.length, ego.width)
        for actor in self.actors:
            if math.hypot(actor.x - ego.x, actor.y - ego.y) > reach + actor.length:
                continue
            s = actor.state()
            if ego_poly.intersects(shapely.Polygon(s.corners())):
                vx, vy = s.velocity
                along = vx * math.cos(ego.heading) + vy * math.sin(ego.heading)
                return Collision(self.t, s.id, s.category, s.label, ego.speed,
                                 max(0.0, ego.speed - along), ego.x)
        return None
