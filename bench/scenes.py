"""Seeded synthetic road scenes for benchmarks: a five-lane road with traffic both ways,
parked cars, cyclists near the kerb and pedestrians on the sidewalks; the ego at 12 m/s in
the middle lane behind a slower lead. Half of the agents carry a 6-point prediction (as a
VAD / UniAD motion head would give), the others move by the kinematic model."""

from __future__ import annotations

import numpy as np

from proto import Agent, Ego, PlanPoint, PredictedPose, Scene

__all__ = ["loadtest_scenes", "road_scene"]

LANES_Y = (-7.0, -3.5, 0.0, 3.5, 7.0)  # [m] lane centres; y > 0 carries oncoming traffic
SIDEWALK_Y = 10.5  # [m]


def _agent(i: int, rng: np.random.Generator, predictions: bool) -> Agent:
    kind = ("vehicle", "vehicle", "vehicle", "pedestrian", "cyclist", "static")[i % 6]
    x = float(rng.uniform(-60.0, 150.0))
    if kind == "vehicle":
        lane = LANES_Y[int(rng.integers(len(LANES_Y)))]
        heading = np.pi if lane > 0 else 0.0
        y, speed, size = lane + float(rng.normal(0, 0.2)), float(rng.uniform(5, 15)), (4.6, 1.9)
    elif kind == "pedestrian":
        y = float(rng.choice([-1, 1]) * SIDEWALK_Y + rng.normal(0, 0.5))
        heading, speed, size = float(rng.choice([0.0, np.pi])), float(rng.uniform(0.5, 2)), (
            0.6, 0.6)
    elif kind == "cyclist":
        y, heading, speed, size = -8.6 + float(rng.normal(0, 0.2)), 0.0, float(
            rng.uniform(3, 7)), (1.8, 0.7)
    else:
        y, heading, speed, size = float(rng.choice([-1, 1]) * 9.0), 0.0, 0.0, (4.5, 1.8)
    heading += float(rng.normal(0, 0.03))
    prediction = None
    if predictions and i % 2 == 0:
        prediction = [PredictedPose(t=0.5 * k, x=x + speed * 0.5 * k * np.cos(heading),
                                    y=y + speed * 0.5 * k * np.sin(heading), heading=heading)
                      for k in range(1, 7)]
    return Agent(id=f"{kind}-{i}", category=kind, x=x, y=y, heading=heading, speed=speed,
                 length=size[0], width=size[1], prediction=prediction)


def road_scene(n_agents: int, seed: int = 0, ego_speed: float = 12.0,
               predictions: bool = True) -> Scene:
    """A reproducible scene with `n_agents` agents (the first one the lead vehicle)."""
    rng = np.random.default_rng(seed)
    agents = [Agent(id="lead", category="vehicle", x=30.0, y=0.0, heading=0.0, speed=10.0,
                    length=4.6, width=1.9)] if n_agents else []
    agents += [_agent(i, rng, predictions) for i in range(1, n_agents)]
    # keep the ego's own spot clear
    agents = [a for a in agents if not (abs(a.x) < 8 and abs(a.y) < 2.5)]
    plan = [PlanPoint(t=0.5 * k, x=ego_speed * 0.5 * k, y=0.0) for k in range(1, 7)]
    road = [[[-80.0, -12.0], [200.0, -12.0], [200.0, 12.0], [-80.0, 12.0]]]
    return Scene(ego=Ego(speed=ego_speed, length=4.9, width=1.9, wheelbase=2.9),
                 agents=agents, plan=plan, drivable_area=road)


def loadtest_scenes(steps: int, seed: int = 7) -> dict[str, list[Scene]]:
    """The load test's scenes (`bench.loadtest.scenes`): `steps` of each layout spread over
    its cycle, and the hazard layout's with every agent's position, heading, speed and yaw
    rate perturbed (seeded), so that contacts fall at any step and some agents turn."""
    from bench.loadtest.scenes import CYCLE_S, Layout, scene_at

    cases = {f"load test {kind} layout": [Scene.model_validate(scene_at(Layout(kind, 0),
                                                                         k * CYCLE_S / steps))
                                          for k in range(steps)]
             for kind in ("hazard", "clear")}
    rng = np.random.default_rng(seed)
    perturbed = []
    for scene in cases["load test hazard layout"]:
        raw = scene.model_dump()
        for agent in raw["agents"]:
            agent["x"] += float(rng.uniform(-3, 3))
            agent["y"] += float(rng.uniform(-2, 2))
            agent["heading"] += float(rng.uniform(-0.6, 0.6))
            agent["speed"] = max(0.0, agent["speed"] + float(rng.uniform(-5, 5)))
            agent["yaw_rate"] = float(rng.uniform(-0.3, 0.3)) if rng.random() < 0.5 else 0.0
        perturbed.append(Scene.model_validate(raw))
    cases["load test hazard layout, perturbed"] = perturbed
    return cases
