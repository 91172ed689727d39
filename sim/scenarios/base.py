"""The Scenario: a name, a seed, protocol parameters and a builder of its initial world."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.world import (
    Actor,
    BicycleParams,
    BicycleState,
    KinematicBicycle,
    PathFollower,
    Road,
    ScriptedSpeed,
    Snapshot,
    Static,
    World,
)

__all__ = ["EGO_PARAMS", "Scenario", "Setup", "kmh", "pedestrian", "vehicle"]

EGO_PARAMS = BicycleParams()


def kmh(v: float) -> float:
    """km/h -> m/s."""
    return v / 3.6


@dataclass
class Setup:
    """What a builder returns: the initial world and what the ego's planner is told."""

    road: Road
    actors: list[Actor]
    ego_start: BicycleState
    cruise_speed: float  # [m/s]
    lane_y: float = 0.0
    route_length: float = 200.0  # [m] from the ego's start
    time_limit: float = 30.0  # [s]
    # the protocol's successful end, e.g. CCRm: the ego has slowed to the target's speed
    done: Callable[[Snapshot], bool] | None = None
    time_headway: float | None = None  # [s] the planner's IDM time gap, if the test sets one
    # [m] world x of the open-loop impact (ego front); a stop counts as the protocol's end
    # only within `stop_zone` metres of it (a stop far before the hazard is not a success)
    conflict_x: float | None = None
    stop_zone: float = 20.0

    def world(self, dt: float) -> World:
        return World(self.road, KinematicBicycle(EGO_PARAMS, self.ego_start, dt), self.actors)


@dataclass(frozen=True)
class Scenario:
    name: str
    suite: str  # ncap, paper, free
    family: str  # CCRs, CCRm, ..., paper-occluded-pedestrian, free-cruise
    ego_speed_kmh: float  # the test speed (Euro NCAP "VUT speed")
    builder: Callable[[Scenario], Setup] = field(compare=False, repr=False)
    seed: int = 0
    params: dict[str, Any] = field(default_factory=dict)
    hazard: bool = True  # False: a hazard-free drive (any emergency braking is needless)
    stop_completes: bool = True  # Euro NCAP end criterion: the test ends when the ego stops
    blind_spot: str = ""  # which AD-stack blind spot makes it collide without AEB

    def build(self) -> Setup:
        return self.builder(self)

    @property
    def rng_seed(self) -> int:
        return _stable(self.name) + self.seed


def _stable(name: str) -> int:
    """A seed offset from the name that does not change between runs (unlike hash())."""
    return sum((i + 1) * ord(c) for i, c in enumerate(name)) % 100_000 * 100


def vehicle(aid: str, x: float, y: float, speed: float = 0.0, *, heading: float = 0.0,
            label: str = "car", color: str = "silver", length: float = 4.5, width: float = 1.8,
            height: float = 1.5, behaviour=None, category: str = "vehicle",
            advert: str | None = None) -> Actor:
    if behaviour is None:
        behaviour = ScriptedSpeed() if speed > 0 else Static()
    return Actor(aid, category, label, x, y, heading, length, width, height, color, behaviour,
                 speed=speed, advert=advert)


def pedestrian(aid: str, points: list[tuple[float, float]], speed: float, t_start: float, *,
               label: str = "adult", category: str = "pedestrian", color: str = "blue") -> Actor:
    pts = np.asarray(points, dtype=float)
    heading = math.atan2(pts[1, 1] - pts[0, 1], pts[1, 0] - pts[0, 0])
    if category == "cyclist":
        length, width, height = 1.8, 0.6, 1.7
    elif label == "child":
        length, width, height = 0.3, 0.45, 1.15
    else:
        length, width, height = 0.35, 0.55, 1.8
    return Actor(aid, category, label, float(pts[0, 0]), float(pts[0, 1]), heading, length,
                 width, height, color, PathFollower(pts, speed, t_start), occludes=False)
