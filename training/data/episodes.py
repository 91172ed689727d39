"""Randomised episodes from the simulator's building blocks, beyond the test suites' grids.

Each family reuses a suite scenario's builder with parameters drawn from ranges (speeds,
overlaps, offsets, impact points, headways, decelerations) instead of the protocols' grid
points, then redraws what the builders fix (target type and colour, clothing) and adds
background traffic (parked cars on the shoulder, oncoming cars, walkers on the sidewalks),
so that a pedestrian or a stopped car is not by itself a hazard. Families the suites lack:

    braking-lead    a lead in the ego lane brakes hard to a stop; its brake lights are the
                    first cue (the ACC's -3.5 m/s^2 cannot follow)
    poster-bus      a bus in the left lane with a person printed on its side: perception
                    reports a pedestrian stepping out (a phantom, like the face truck)
    CPNA-occluded   the nearside adult steps out from behind a van parked on the shoulder

An episode's scenario, environment (weather, light, scene) and policy (the AD stack alone,
or the rule AEB acting) are drawn from `numpy.random.default_rng((seed, index))`: one
index, one episode, whatever the worker count.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cache

import numpy as np

from sim.render import Environment
from sim.scenarios import ncap, paper
from sim.scenarios.base import Scenario, Setup, kmh, pedestrian, vehicle
from sim.scenarios.free import free_suite
from sim.world import BicycleState, IDMDriver, Road, ScriptedSpeed, SpeedEvent

from .rollout import Policy

__all__ = ["FAMILIES", "EpisodeSpec", "build_setup", "draw_episode"]

# family -> (weight, suite family whose builder it reuses, or None for one of ours)
FAMILIES: dict[str, tuple[float, str | None]] = {
    "CCRs": (9.0, "CCRs"), "CCRm": (6.0, "CCRm"), "CCRb": (4.0, "CCRb"),
    "braking-lead": (7.0, None), "CPNA": (6.0, "CPNA"), "CPNA-occluded": (4.0, "CPNA"),
    "CPNCO": (5.0, "CPNCO"), "CPFA": (5.0, "CPFA"), "CPLA": (4.0, "CPLA"),
    "CBLA": (4.0, "CBLA"), "paper-occluded-pedestrian": (8.0, "paper-occluded-pedestrian"),
    "paper-face-truck": (6.0, "paper-face-truck"), "poster-bus": (4.0, None),
    "free-cruise": (2.0, "free-cruise"), "free-follow": (3.0, "free-follow"),
    "free-parked": (3.0, "free-parked"), "free-traffic": (3.0, "free-traffic"),
    "free-junction-green": (2.0, "free-junction-green"),
    "free-junction-red": (2.0, "free-junction-red"),
}
HAZARD_FREE = {"paper-face-truck", "poster-bus", "free-cruise", "free-follow", "free-parked",
               "free-traffic", "free-junction-green", "free-junction-red"}
MAX_EPISODE_S = 16.0  # [s] later moments add only more cruising
MAX_FREE_S = 8.0  # [s] hazard-free drives give normal moments only: a shorter drive suffices
LONG_FREE = {"free-junction-green", "free-junction-red"}  # their event comes late
WEATHER_P = {"sunny": 0.4, "rainy": 0.2, "snowy": 0.15, "foggy": 0.25}
NIGHT_P, URBAN_P, RULE_POLICY_P = 0.35, 0.5, 0.3
PAINT = ("white", "black", "silver", "red", "blue", "yellow", "green", "orange")
CLOTHES = ("blue", "red", "green", "yellow", "black", "white", "orange")
# (label, length, width, height) of the vehicle targets
TARGET_TYPES = (("car", 4.5, 1.8, 1.5), ("car", 4.7, 1.85, 1.6), ("SUV", 4.8, 1.95, 1.8),
                ("van", 5.2, 2.0, 2.2))


@dataclass(frozen=True)
class EpisodeSpec:
    index: int
    seed: int
    family: str
    scenario: Scenario
    environment: Environment
    policy: Policy

    @property
    def id(self) -> str:
        return f"ep{self.index:06d}"

    @property
    def hazard(self) -> bool:
        return self.family not in HAZARD_FREE


@cache
def _templates() -> dict[str, Scenario]:
    out: dict[str, Scenario] = {}
    for sc in ncap.ncap_suite() + paper.paper_suite() + free_suite():
        out.setdefault(sc.family, sc)
    return out


def _sign(rng: np.random.Generator) -> float:
    return -1.0 if rng.random() < 0.5 else 1.0


def _params(family: str, rng: np.random.Generator) -> tuple[float, dict]:
    """(ego test speed [km/h], builder parameters) drawn from ranges."""
    u = rng.uniform
    if family == "CCRs":
        return u(10, 60), {"overlap_pct": _sign(rng) * u(50, 100)}
    if family == "CCRm":
        return u(30, 80), {"overlap_pct": _sign(rng) * u(60, 100), "target_kmh": 20}
    if family == "CCRb":
        return 50.0, {"decel": u(2, 7), "headway_m": u(12, 40), "target_kmh": 50}
    if family == "braking-lead":
        return u(30, 70), {"gap_m": u(10, 30), "brake_at_s": u(2.5, 6.0), "decel": u(5, 9)}
    if family in ("CPNA", "CPNA-occluded"):
        return u(15, 60), {"impact_pct": u(15, 85), "vru_kmh": 5}
    if family == "CPNCO":
        return u(15, 60), {"impact_pct": 50, "vru_kmh": 5}
    if family == "CPFA":
        return u(15, 60), {"impact_pct": 50, "vru_kmh": 8}
    if family == "CPLA":
        return u(15, 60), {"impact_pct": u(20, 80), "vru_kmh": 5}
    if family == "CBLA":
        return u(25, 60), {"impact_pct": u(25, 75), "vru_kmh": 15}
    if family == "paper-occluded-pedestrian":
        return u(35, 60), {"ped_kmh": u(4, 7), "impact_y": u(-0.6, 0.8),
                           "van_stopped_s": u(1.0, 3.0)}
    if family in ("paper-face-truck", "poster-bus"):
        return u(45, 65), {"truck_kmh": u(25, 42)}
    if family == "free-junction-red":
        return u(30, 60), {"red_until_s": u(8, 14)}
    return u(30, 60), {}


def _braking_lead(sc: Scenario) -> Setup:
    """A followed lead brakes hard to a stop at `brake_at_s`."""
    v, p = kmh(sc.ego_speed_kmh), sc.params
    ev = SpeedEvent(p["brake_at_s"], -p["decel"], 0.0)
    lead = vehicle("lead", paper.EGO_FRONT + p["gap_m"] + 2.25, 0.0, v, color="silver",
                   behaviour=ScriptedSpeed((ev,)))
    return Setup(Road(), [lead], BicycleState(speed=v), v, route_length=250.0,
                 time_limit=p["brake_at_s"] + 8.0, time_headway=max(0.5, p["gap_m"] / v))


def _poster_bus(sc: Scenario) -> Setup:
    v, vb = kmh(sc.ego_speed_kmh), kmh(sc.params["truck_kmh"])
    bus = vehicle("bus", 30.0, 3.5, vb, label="bus", color="blue", length=12.0, width=2.55,
                  height=3.2, advert="poster", behaviour=IDMDriver(vb))
    return Setup(Road(), [bus], BicycleState(speed=v), v, route_length=220.0,
                 time_limit=220.0 / v + 8.0)


_OWN_BUILDERS = {"braking-lead": _braking_lead, "poster-bus": _poster_bus}


def draw_episode(seed: int, index: int) -> EpisodeSpec:
    """Episode `index` of a build seeded `seed`."""
    rng = np.random.default_rng((seed, index))
    names = list(FAMILIES)
    weights = np.array([FAMILIES[n][0] for n in names])
    family = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    speed, params = _params(family, rng)
    suite_family = FAMILIES[family][1]
    if suite_family is None:
        scenario = Scenario(family, "data", family, speed, _OWN_BUILDERS[family],
                            params=params, hazard=family not in HAZARD_FREE,
                            stop_completes=False)
    else:
        template = _templates()[suite_family]
        scenario = dataclasses.replace(template, name=family, family=family,
                                       ego_speed_kmh=speed, params=params)
    scenario = dataclasses.replace(scenario, name=f"{family}-{index:06d}",
                                   seed=int(rng.integers(0, 2 ** 31)))
    weathers = list(WEATHER_P)
    weather = weathers[int(rng.choice(len(weathers), p=list(WEATHER_P.values())))]
    env = Environment(weather, "night" if rng.random() < NIGHT_P else "day",  # type: ignore
                      "urban" if rng.random() < URBAN_P else "rural")
    policy: Policy = "rule" if rng.random() < RULE_POLICY_P else "none"
    return EpisodeSpec(index, seed, family, scenario, env, policy)


def build_setup(spec: EpisodeSpec) -> Setup:
    """The episode's initial world: the scenario's, restyled, with background traffic."""
    rng = np.random.default_rng((spec.seed, spec.index, 1))
    setup = spec.scenario.build()
    for actor in setup.actors:
        if actor.category == "vehicle" and actor.id in ("target", "lead"):
            label, length, width, height = TARGET_TYPES[int(rng.integers(len(TARGET_TYPES)))]
            actor.label, actor.length, actor.width, actor.height = label, length, width, height
            actor.color = str(rng.choice(PAINT))
        elif actor.category == "vehicle" and actor.advert is not None:
            actor.color = str(rng.choice(PAINT))
        elif actor.category in ("pedestrian", "cyclist"):
            actor.color = str(rng.choice(CLOTHES))
    conflict = _conflict_x(setup)
    if spec.family == "CPNA-occluded" and conflict is not None:
        setup.actors.append(vehicle("parked-van", conflict - 4.5, -2.95, label="parked van",
                                    color=str(rng.choice(PAINT)), length=5.0, width=2.0,
                                    height=2.3))
    setup.actors.extend(_background(setup, rng, conflict))
    cap = MAX_FREE_S if not spec.hazard and spec.family not in LONG_FREE else MAX_EPISODE_S
    setup.time_limit = min(setup.time_limit, cap)
    return setup


def _conflict_x(setup: Setup) -> float | None:
    if setup.conflict_x is not None:
        return setup.conflict_x
    crossing = [a.x for a in setup.actors if a.category in ("pedestrian", "cyclist")]
    return crossing[0] if crossing else None


def _background(setup: Setup, rng: np.random.Generator, conflict: float | None) -> list:
    """Parked cars (away from the hazard's conflict point), oncoming cars, sidewalk walkers."""
    road, out = setup.road, []
    occupied = [a.x for a in setup.actors if abs(a.y + 2.95) < 1.0]
    for i in range(int(rng.integers(0, 4))):
        x = float(rng.uniform(15.0, 160.0))
        if (conflict is not None and abs(x - conflict) < 15.0) or any(
                abs(x - o) < 7.0 for o in occupied):
            continue
        occupied.append(x)
        out.append(vehicle(f"bg-parked-{i}", x, -2.95, label="parked car",
                           color=str(rng.choice(PAINT))))
    for i in range(int(rng.integers(0, 4))):
        speed = kmh(float(rng.uniform(30, 60)))
        out.append(vehicle(f"bg-oncoming-{i}", float(rng.uniform(40.0, 260.0)),
                           7.0 if rng.random() < 0.5 else 10.5, speed, heading=math.pi,
                           color=str(rng.choice(PAINT)), behaviour=IDMDriver(speed)))
    for i in range(int(rng.integers(0, 4))):
        y = road.y_right_curb - 1.5 if rng.random() < 0.6 else road.y_left_edge + 1.5
        x0 = float(rng.uniform(5.0, 150.0))
        d = _sign(rng)
        out.append(pedestrian(f"bg-walker-{i}", [(x0, y), (x0 + d * 80.0, y)],
                              float(rng.uniform(0.8, 1.6)), 0.0,
                              color=str(rng.choice(CLOTHES))))
    return out
