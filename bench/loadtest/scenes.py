"""Per-stream road scenes that evolve with time, and their front-camera frames.

A layout is a seeded arrangement of 11-12 agents on the simulator's default road (four
lanes, shoulder, sidewalks), the ego in lane 0 at 12 m/s. Positions are analytic in time
over a cycle of `CYCLE_S` seconds, then the layout starts again:

- `hazard`: a stopped car in the ego's lane, 68 m ahead (bumper to bumper) at the start of
  the cycle and 8 m at its end: the rules go from normal through a warning to an
  emergency brake in every cycle (the ego does not brake: the load is open loop).
- `clear`: a lead car at the ego's speed 30 m ahead; the rules stay normal.

Both carry the same company: cars in the left lane, oncoming traffic, parked cars on the
shoulder, pedestrians on the sidewalks, a cyclist on the shoulder. Scenes are plain dicts in
the contract's shape (`proto.Scene`, ego frame), sampled every `SCENE_STEP_S`; frames are
rendered by the simulator's `FrontCamera` at `frame_hz` and encoded as base64 PNG, all
before the run, so nothing is built or rendered while it is measured.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["CYCLE_S", "EGO_SPEED", "SCENE_STEP_S", "Layout", "Scenery", "actors_at",
           "build_scenery", "scene_at"]

CYCLE_S = 5.0  # [s] one approach to the stopped car: 60 m at the ego's speed
EGO_SPEED = 12.0  # [m/s]
SCENE_STEP_S = 0.05  # [s] scenes are sampled at 20 Hz, the fastest AD-stack rate in view
HAZARD_GAP_M = 68.0  # [m] bumper to bumper at the start of a hazard cycle
LEAD_GAP_M = 30.0  # [m] a clear layout's lead car, at the ego's speed
EGO = {"length": 4.9, "width": 1.9, "wheelbase": 2.9}
CAR = (4.6, 1.9, 1.5)  # length, width, height [m]
RIGHT_SIDEWALK_Y, LEFT_SIDEWALK_Y, SHOULDER_Y = -5.75, 13.75, -3.0
COLOURS = ("white", "black", "silver", "red", "blue", "grey")


@dataclass(frozen=True)
class Layout:
    kind: str  # "hazard" or "clear"
    seed: int


@dataclass(frozen=True)
class _Mover:
    id: str
    category: str
    label: str
    x0: float  # [m] world frame at the cycle's start
    y: float
    heading: float
    speed: float
    size: tuple[float, float, float]
    colour: str
    predicted: bool


def _movers(layout: Layout) -> list[_Mover]:
    rng = np.random.default_rng([layout.seed, 0 if layout.kind == "hazard" else 1])
    ego_front = EGO["length"] / 2

    def colour() -> str:
        return str(rng.choice(COLOURS))

    if layout.kind == "hazard":
        key = _Mover("stopped-car", "vehicle", "car", ego_front + HAZARD_GAP_M + CAR[0] / 2,
                     0.0, 0.0, 0.0, CAR, colour(), False)
    else:
        key = _Mover("lead-car", "vehicle", "car", ego_front + LEAD_GAP_M + CAR[0] / 2,
                     0.0, 0.0, EGO_SPEED, CAR, colour(), True)
    out = [key]
    for i in range(2):  # left lane, same direction
        out.append(_Mover(f"car-l{i}", "vehicle", "car", float(rng.uniform(-20, 110)), 3.5,
                          0.0, float(rng.uniform(9, 15)), CAR, colour(), True))
    for i in range(3):  # oncoming
        out.append(_Mover(f"car-o{i}", "vehicle", "car", float(rng.uniform(40, 160)),
                          float(rng.choice([7.0, 10.5])), math.pi, float(rng.uniform(10, 15)),
                          CAR, colour(), True))
    for i in range(2):  # parked on the shoulder
        out.append(_Mover(f"parked-{i}", "static", "parked car", float(rng.uniform(15, 120)),
                          SHOULDER_Y - 0.3, 0.0, 0.0, CAR, colour(), False))
    for i, y in enumerate((RIGHT_SIDEWALK_Y, LEFT_SIDEWALK_Y)):
        out.append(_Mover(f"ped-{i}", "pedestrian", "adult", float(rng.uniform(10, 90)),
                          y, float(rng.choice([0.0, math.pi])), float(rng.uniform(0.8, 1.6)),
                          (0.6, 0.6, 1.7), "blue", False))
    out.append(_Mover("cyclist-0", "cyclist", "bicycle", float(rng.uniform(20, 80)),
                      SHOULDER_Y + 0.4, 0.0, float(rng.uniform(4, 6)), (1.8, 0.7, 1.6),
                      "red", False))
    if rng.random() < 0.5:
        out.append(_Mover("ped-2", "pedestrian", "adult", float(rng.uniform(5, 60)),
                          RIGHT_SIDEWALK_Y - 0.8, 0.0, 1.2, (0.6, 0.6, 1.7), "green", False))
    return out


def actors_at(layout: Layout, t: float) -> tuple[float, list[tuple[_Mover, float, float]]]:
    """(the ego's x, [(agent, x, y)]) in the world frame at time t of the cycle."""
    phase = t % CYCLE_S
    moved = []
    for m in _movers(layout):
        moved.append((m, m.x0 + m.speed * math.cos(m.heading) * phase, m.y))
    return EGO_SPEED * phase, moved


def scene_at(layout: Layout, t: float, y_right_curb: float = -4.25,
             y_left_edge: float = 12.25) -> dict:
    """The scene at time t of the cycle, as the AD stack would send it (ego frame: the ego
    at the origin heading +x, a straight plan at its speed, the road as drivable area)."""
    ego_x, moved = actors_at(layout, t)
    agents = []
    for m, x, y in moved:
        agent = {"id": m.id, "category": m.category, "x": round(x - ego_x, 3), "y": y,
                 "heading": m.heading, "speed": m.speed, "length": m.size[0],
                 "width": m.size[1], "attributes": {"color": m.colour, "label": m.label}}
        if m.predicted:
            c, s = math.cos(m.heading), math.sin(m.heading)
            agent["prediction"] = [
                {"t": 0.5 * k, "x": round(x - ego_x + m.speed * 0.5 * k * c, 3),
                 "y": round(y + m.speed * 0.5 * k * s, 3), "heading": m.heading}
                for k in range(1, 7)]
        agents.append(agent)
    plan = [{"t": 0.5 * k, "x": EGO_SPEED * 0.5 * k, "y": 0.0} for k in range(1, 7)]
    road = [[[-50.0 - ego_x, y_right_curb], [400.0 - ego_x, y_right_curb],
             [400.0 - ego_x, y_left_edge], [-50.0 - ego_x, y_left_edge]]]
    return {"ego": {"speed": EGO_SPEED, **EGO}, "agents": agents, "plan": plan,
            "drivable_area": road}


def _snapshot(layout: Layout, t: float):
    from sim.world import EgoState, Snapshot
    from sim.world.actors import ActorState

    ego_x, moved = actors_at(layout, t)
    ego = EgoState(ego_x, 0.0, 0.0, EGO_SPEED, 0.0, 0.0, EGO["length"], EGO["width"],
                   EGO["wheelbase"])
    actors = tuple(ActorState(id=m.id, category=m.category, label=m.label, x=x, y=y,
                              heading=m.heading, speed=m.speed, accel=0.0, length=m.size[0],
                              width=m.size[1], height=m.size[2], color=m.colour)
                   for m, x, y in moved)
    return Snapshot(t % CYCLE_S, ego, actors, {})


@dataclass
class Scenery:
    """Pre-encoded request tails per layout: `tails[layout][i]` is the JSON after the
    timestamp for scene step i of the cycle (`,"scene":{...},"frame":"..."}`)."""

    tails: dict[Layout, list[bytes]]
    frame_bytes: dict[Layout, list[int]]  # base64 characters of each step's frame

    def tail(self, layout: Layout, t: float) -> bytes:
        steps = self.tails[layout]
        return steps[int((t % CYCLE_S) / SCENE_STEP_S) % len(steps)]


def build_scenery(layouts: list[Layout], *, frame_size: int, frame_hz: float,
                  on_frame: Callable[[], object] | None = None) -> Scenery:
    """Scenes for every step of each layout's cycle and frames at `frame_hz` (a step takes
    the frame of its time, floored to the frame grid). `on_frame` is called per rendered
    frame (a progress bar)."""
    from sim.render import FrontCamera
    from sim.world import Road

    road = Road()
    camera = FrontCamera(frame_size, frame_size)
    steps = round(CYCLE_S / SCENE_STEP_S)
    n_frames = max(1, round(CYCLE_S * frame_hz))
    tails, sizes = {}, {}
    for layout in layouts:
        frames = []
        for j in range(n_frames):
            frames.append(camera.render_b64(road, _snapshot(layout, j / frame_hz)))
            if on_frame is not None:
                on_frame()
        rows, lens = [], []
        for i in range(steps):
            t = i * SCENE_STEP_S
            frame = frames[min(n_frames - 1, int(t * frame_hz + 1e-9))]
            scene = json.dumps(scene_at(layout, t, road.y_right_curb, road.y_left_edge),
                               separators=(",", ":"))
            rows.append(f',"scene":{scene},"frame":"{frame}"}}'.encode())
            lens.append(len(frame))
        tails[layout], sizes[layout] = rows, lens
    return Scenery(tails, sizes)
