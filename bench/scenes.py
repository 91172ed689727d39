"""Seeded synthetic scenes for benchmarks and property tests: an ego on a straight road at
speed with `n_agents` vehicles, pedestrians and cyclists scattered ahead and beside it."""

from __future__ import annotations

import numpy as np

from proto import Agent, Ego, PlanPoint, PredictedPose, Scene

CATEGORIES = ("vehicle", "vehicle", "pedestrian", "cyclist", "static")


def random_scene(n_agents: int, seed: int = 0, with_predictions: bool = True,
                 ego_speed: float = 12.0) -> Scene:
    rng = np.random.default_rng(seed)
    plan = [PlanPoint(t=0.5 * (k + 1), x=ego_speed * 0.5 * (k + 1), y=0.0) for k in range(6)]
    agents = []
    for i in range(n_agents):
        category = CATEGORIES[i % len(CATEGORIES)]
        size = {"vehicle": (4.5, 1.8), "pedestrian": (0.6, 0.6), "cyclist": (1.8, 0.6),
                "static": (1.0, 1.0)}[category]
        x, y = float(rng.uniform(-30, 120)), float(rng.uniform(-12, 12))
        heading = float(rng.uniform(-np.pi, np.pi))
        speed = 0.0 if category == "static" else float(rng.uniform(0, 15 if category == "vehicle"
                                                                     else 3))
        prediction = None
        if with_predictions and i % 2 == 0:
            prediction = [PredictedPose(t=0.5 * (k + 1),
                                        x=x + speed * 0.5 * (k + 1) * np.cos(heading),
                                        y=y + speed * 0.5 * (k + 1) * np.sin(heading),
                                        heading=heading) for k in range(6)]
        agents.append(Agent(id=f"a{i}", category=category, x=x, y=y, heading=heading,
                            speed=speed, length=size[0], width=size[1], prediction=prediction))
    return Scene(ego=Ego(speed=ego_speed), agents=agents, plan=plan,
                 drivable_area=[[[-50.0, -7.0], [200.0, -7.0], [200.0, 7.0], [-50.0, 7.0]]])
