"""Hand-built scenes for the rule-AEB tests (the contract's example among them)."""

from __future__ import annotations

import math

from proto import Agent, Ego, PlanPoint, Scene

EGO_LENGTH, EGO_WIDTH = 4.9, 1.9


def straight_plan(speed: float, n: int = 6, step: float = 0.5, y: float = 0.0
                  ) -> list[PlanPoint]:
    return [PlanPoint(t=step * (k + 1), x=speed * step * (k + 1), y=y) for k in range(n)]


def arc_plan(speed: float, radius: float, n: int = 6, step: float = 0.5) -> list[PlanPoint]:
    """A left turn of `radius` [m] from the origin heading +x, centre at (0, radius)."""
    points = []
    for k in range(1, n + 1):
        angle = speed * step * k / radius
        points.append(PlanPoint(t=step * k, x=radius * math.sin(angle),
                                y=radius * (1 - math.cos(angle))))
    return points


def vehicle(agent_id: str, x: float, y: float, heading: float = 0.0, speed: float = 0.0,
            **kwargs: object) -> Agent:
    return Agent(id=agent_id, category="vehicle", x=x, y=y, heading=heading, speed=speed,
                 length=4.5, width=1.8, **kwargs)


def scene(speed: float, agents: list[Agent], plan: list[PlanPoint] | None = None,
          **kwargs: object) -> Scene:
    return Scene(ego=Ego(speed=speed, length=EGO_LENGTH, width=EGO_WIDTH, wheelbase=2.9),
                 agents=agents, plan=plan or straight_plan(speed), **kwargs)


CONTRACT_EXAMPLE = {
    "ego": {"x": 0.0, "y": 0.0, "heading": 0.0, "speed": 10.0, "acceleration": 0.0,
            "length": 4.9, "width": 1.9, "wheelbase": 2.9},
    "agents": [
        {"id": "veh-7", "category": "vehicle", "x": 15.0, "y": 0.0, "heading": 0.0,
         "speed": 0.0, "acceleration": 0.0, "yaw_rate": 0.0, "length": 4.5, "width": 1.8,
         "attributes": {"color": "black"},
         "prediction": [{"t": 0.5, "x": 15.0, "y": 0.0, "heading": 0.0}]}
    ],
    "plan": [{"t": 0.5, "x": 5.0, "y": 0.0}, {"t": 1.0, "x": 10.0, "y": 0.0},
             {"t": 1.5, "x": 15.0, "y": 0.0}, {"t": 2.0, "x": 20.0, "y": 0.0},
             {"t": 2.5, "x": 25.0, "y": 0.0}, {"t": 3.0, "x": 30.0, "y": 0.0}],
    "drivable_area": [[[-10, -3.5], [100, -3.5], [100, 3.5], [-10, 3.5]]],
    "params": {"dt": 0.2, "horizon": 3.0},
}
# ego front at 2.45 m, the car's rear at 15 - 2.25 = 12.75 m: 10.3 m at 10 m/s
CONTRACT_CONTACT_TIME = (15.0 - 2.25 - 2.45) / 10.0
