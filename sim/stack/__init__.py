"""The imperfect AD stack the AEB protects: perception from ground truth and a planner."""

from .perception import Detection, Perception, PerceptionConfig
from .planner import Planner, PlannerConfig, PlanOutput, to_scene

__all__ = ["Detection", "Perception", "PerceptionConfig", "PlanOutput", "Planner",
           "PlannerConfig", "to_scene"]
