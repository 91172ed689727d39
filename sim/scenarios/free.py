"""Hazard-free drives: traffic, parked cars, pedestrians on the sidewalks, an intersection.

Nothing here should make a good AEB brake; every emergency brake counts as needless.
"""

from __future__ import annotations

import numpy as np

from sim.world import BicycleState, IDMDriver, IDMParams, Intersection, Road, TrafficLight

from .base import Scenario, Setup, kmh, pedestrian, vehicle

__all__ = ["free_suite"]

X_JUNCTION = 160.0


def _cruise(sc: Scenario) -> Setup:
    v = kmh(sc.ego_speed_kmh)
    return Setup(Road(), [], BicycleState(speed=v), v, route_length=200.0,
                 time_limit=200.0 / v + 8.0)


def _follow(sc: Scenario) -> Setup:
    v = kmh(sc.ego_speed_kmh)
    lead = vehicle("lead", 35.0, 0.0, kmh(40.0), color="blue",
                   behaviour=IDMDriver(kmh(40.0)))
    return Setup(Road(), [lead], BicycleState(speed=kmh(40.0)), v, route_length=200.0,
                 time_limit=200.0 / kmh(40.0) + 8.0)


def _parked(sc: Scenario) -> Setup:
    v = kmh(sc.ego_speed_kmh)
    rng = np.random.default_rng(sc.rng_seed)
    actors = []
    for i, x in enumerate(np.arange(30.0, 190.0, 14.0)):
        actors.append(vehicle(f"parked-{i}", float(x + rng.uniform(-2, 2)), -2.95,
                              label="parked car", color=str(rng.choice(["black", "silver",
                                                                        "red", "white"]))))
    for i, (x0, y, d) in enumerate(((20.0, -5.8, 1), (90.0, -5.8, -1), (60.0, 13.7, 1))):
        actors.append(pedestrian(f"walker-{i}", [(x0, y), (x0 + d * 60.0, y)], 1.3, 0.0))
    return Setup(Road(), actors, BicycleState(speed=v), v, route_length=200.0,
                 time_limit=200.0 / v + 8.0)


def _traffic(sc: Scenario) -> Setup:
    v = kmh(sc.ego_speed_kmh)
    actors = []
    for i, x in enumerate((60.0, 110.0, 170.0, 240.0)):
        actors.append(vehicle(f"oncoming-{i}", x, 7.0 if i % 2 else 10.5, kmh(50.0),
                              heading=np.pi, color="red" if i % 2 else "silver",
                              behaviour=IDMDriver(kmh(50.0))))
    actors.append(vehicle("left-lane-0", -15.0, 3.5, kmh(75.0), color="black",
                          behaviour=IDMDriver(kmh(75.0))))
    actors.append(vehicle("left-lane-1", 40.0, 3.5, kmh(45.0), label="truck", color="blue",
                          length=10.0, width=2.5, height=3.4, behaviour=IDMDriver(kmh(45.0))))
    return Setup(Road(), actors, BicycleState(speed=v), v, route_length=220.0,
                 time_limit=220.0 / v + 8.0)


def _junction(sc: Scenario) -> Setup:
    v = kmh(sc.ego_speed_kmh)
    j = Intersection(X_JUNCTION)
    red_first = sc.params.get("red_until_s")
    schedule = ((0.0, "red"), (red_first, "green")) if red_first else ((0.0, "green"),)
    light = TrafficLight("tl-ego", j.stop_line_x + 0.5, -5.0, 0.0, j.stop_line_x, schedule)
    road = Road(intersection=j, lights=(light,))
    actors = [vehicle("cross-0", X_JUNCTION - 1.75, -13.0, 0.0, heading=np.pi / 2,
                      color="red"),
              vehicle("cross-1", X_JUNCTION + 1.75, 24.0, 0.0, heading=-np.pi / 2,
                      color="white"),
              pedestrian("waiting-0", [(j.crosswalk_x[0] - 2.0, -5.5),
                                       (j.crosswalk_x[0] - 2.0, -5.6)], 0.0, 0.0),
              vehicle("lead", 30.0, 0.0, v * 0.8, color="green",
                      behaviour=IDMDriver(v * 0.8, IDMParams()))]
    return Setup(road, actors, BicycleState(speed=v), v, route_length=X_JUNCTION + 40.0,
                 time_limit=(X_JUNCTION + 40.0) / v + 15.0 + (red_first or 0.0))


def free_suite(seed: int = 0) -> list[Scenario]:
    out = []
    families = (("free-cruise", _cruise, {}), ("free-follow", _follow, {}),
                ("free-parked", _parked, {}), ("free-traffic", _traffic, {}),
                ("free-junction-green", _junction, {}),
                ("free-junction-red", _junction, {"red_until_s": 14.0}))
    for family, builder, params in families:
        for v in (40, 60):
            out.append(Scenario(f"{family}-{v}kmh", "free", family, v, builder, seed,
                                dict(params), hazard=False, stop_completes=False,
                                blind_spot="none: hazard-free"))
    return out
