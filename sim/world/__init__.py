"""The simulated world: road, ego dynamics, car following, actors; no rendering here."""

from .actors import (
                     COLORS,
                     Actor,
                     ActorState,
                     IDMDriver,
                     PathFollower,
                     ScriptedSpeed,
                     SpeedEvent,
                     Static,
                     box_corners,
)
from .dynamics import BicycleParams, BicycleState, KinematicBicycle, braking_distance
from .idm import IDMParams, idm_accel
from .road import Intersection, Lane, Road, TrafficLight
from .world import Collision, EgoState, Snapshot, World

__all__ = [
    "COLORS", "Actor", "ActorState", "BicycleParams", "BicycleState", "Collision", "EgoState",
    "IDMDriver", "IDMParams", "Intersection", "KinematicBicycle", "Lane", "PathFollower",
    "Road", "ScriptedSpeed", "Snapshot", "SpeedEvent", "Static", "TrafficLight", "World",
    "box_corners", "braking_distance", "idm_accel",
]
