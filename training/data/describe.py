"""What the second round's answer says: the critical objects of a moment, from ground truth.

An object is a candidate when the camera sees it: within `RANGE_M` and `HALF_FOV_DEG` of the
ego's heading (the paper's Bench2Drive rule: 35 m, 45 degrees), not hidden (the perception
layer's line-of-sight test) and with a box in the frame. The most critical come first: the
one the counterfactual future touches, then those carrying a printed person (the phantom's
source), then by how close they are to the ego's lane ahead. Each gets its noun, colour,
position words (the rule AEB's sectors), distance (centre to centre), what it is doing, a
visible cue (brake lights, a printed face or poster) and its 2-D box from the renderer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import shapely

from services.rule_aeb.prompt import relative_position
from sim.render import FrontCamera
from sim.stack import Perception, PerceptionConfig
from sim.world import ActorState, EgoState, Snapshot

from .qa import CriticalObject

__all__ = ["HALF_FOV_DEG", "RANGE_M", "Described", "describe"]

RANGE_M = 35.0
CONTACT_RANGE_M = 80.0  # [m] the actor the future touches is listed whenever the camera sees it
HALF_FOV_DEG = 45.0
MAX_OBJECTS = 3
# line of sight as the perception layer tests it, out to the contact range
_SIGHT = Perception(PerceptionConfig(range_m=CONTACT_RANGE_M, side_range_m=CONTACT_RANGE_M))
_NOUNS = {"adult": "pedestrian", "child": "child", "bicycle": "cyclist"}
_ADVERT_NOTES = {"face": "a face is printed on its side",
                 "poster": "a poster of a person is printed on its side"}


@dataclass(frozen=True)
class Described:
    """The listed objects and, by actor id, each one's description (listed or not)."""

    objects: list[CriticalObject]
    ids: list[str]  # actor id of each listed object
    by_id: dict[str, CriticalObject]
    hidden_by: str | None = None  # the actor hiding the contact actor from the camera


def _frame(ego: EgoState, a: ActorState) -> tuple[float, float]:
    """(ahead, left) of the actor's centre in the ego frame [m]."""
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    dx, dy = a.x - ego.x, a.y - ego.y
    return dx * c + dy * s, -dx * s + dy * c


def motion(ego: EgoState, a: ActorState) -> str:
    """What the actor does, as a clause after 'it'."""
    ahead, left = _frame(ego, a)
    rel = math.cos(a.heading - ego.heading)
    lateral = a.speed * math.sin(a.heading - ego.heading)  # + towards the ego's left
    if a.category == "vehicle" or a.category == "static":
        if a.speed < 0.3:
            return "is parked at the roadside" if "parked" in a.label else "is stopped"
        if a.accel < -0.5:
            return "is braking"
        if rel > 0.7:
            return "is driving ahead in the same direction"
        return "is coming towards the ego vehicle" if rel < -0.7 else "is crossing the road"
    if a.speed < 0.2:
        return "is standing still"
    if abs(lateral) > 0.5 * a.speed:
        towards = (left > 0) != (lateral > 0)  # moving towards the ego's path
        side = "left" if left > 0 else "right"
        return f"is crossing from the {side}" if towards else "is moving away from the road"
    verb = "riding" if a.category == "cyclist" else "walking"
    return f"is {verb} along the road"


def describe_actor(snap: Snapshot, a: ActorState, camera: FrontCamera) -> CriticalObject:
    ego = snap.ego
    note = None
    if a.advert in _ADVERT_NOTES:
        note = _ADVERT_NOTES[a.advert]
    elif a.category == "vehicle" and a.brake_light:
        note = "its brake lights are on"
    return CriticalObject(noun=_NOUNS.get(a.label, a.label), position=relative_position(ego, a),
                          motion=motion(ego, a), color=a.color,
                          distance=round(math.hypot(a.x - ego.x, a.y - ego.y), 2),
                          box=camera.box_of(snap, a), note=note)


def _occluder(snap: Snapshot, target: ActorState) -> str | None:
    """The nearest actor that blocks the line of sight from the ego's front to `target`."""
    ego = snap.ego
    sight = shapely.LineString([ego.front, (target.x, target.y)])
    best: tuple[float, str] | None = None
    for a in snap.actors:
        if a.id == target.id or not a.occludes:
            continue
        if shapely.Polygon(a.corners()).intersects(sight):
            d = math.hypot(a.x - ego.x, a.y - ego.y)
            if best is None or d < best[0]:
                best = (d, a.id)
    return best[1] if best else None


def describe(snap: Snapshot, camera: FrontCamera, contact_id: str | None = None
             ) -> Described:
    """The critical objects of a moment (at most MAX_OBJECTS, most critical first).

    The actor the counterfactual future touches comes first when the camera sees it (up to
    CONTACT_RANGE_M); when it is in view but hidden, the actor hiding it comes first and is
    named in `hidden_by`."""
    ego = snap.ego
    actors = list(snap.actors)
    visible = _SIGHT.visible_mask(snap, actors) if actors else []
    in_view: dict[str, bool] = {}
    hidden_by = None
    for a, vis in zip(actors, visible, strict=True):
        ahead, left = _frame(ego, a)
        dist = math.hypot(ahead, left)
        bearing = math.degrees(math.atan2(left, ahead))
        limit = CONTACT_RANGE_M if a.id == contact_id else RANGE_M
        in_cone = ahead > 0.0 and dist <= limit and abs(bearing) <= HALF_FOV_DEG
        if a.id == contact_id and in_cone and not vis:
            hidden_by = _occluder(snap, a)
        in_view[a.id] = bool(vis) and in_cone and camera.box_of(snap, a) is not None
    scored: list[tuple[tuple, ActorState]] = []
    for a in actors:
        if not in_view[a.id] and not (a.id == hidden_by and camera.box_of(snap, a)):
            continue
        ahead, left = _frame(ego, a)
        key = (a.id != contact_id, a.id != hidden_by, a.advert is None, abs(left) > 2.5,
               math.hypot(ahead, left))
        scored.append((key, a))
    scored.sort(key=lambda item: item[0])
    chosen = [a for _, a in scored[:MAX_OBJECTS]]
    by_id = {a.id: describe_actor(snap, a, camera) for a in chosen}
    if contact_id is not None and contact_id not in by_id:
        hit = next((a for a in actors if a.id == contact_id), None)
        if hit is not None:
            by_id[contact_id] = describe_actor(snap, hit, camera)
    return Described([by_id[a.id] for a in chosen], [a.id for a in chosen], by_id,
                     hidden_by if hidden_by in by_id else None)
