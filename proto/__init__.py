"""The Dual-AEB wire contract as pydantic v2 models (this package is the contract).

Every service parses its bodies with these models; `python -m proto.export` rewrites the
JSON Schemas under `proto/schemas/`, and a test fails when they drift from the models.
"""

from .common import Action, Category, Mode
from .gateway import DecideRequest, DecideResponse, DecideTimings, FallbackReason, Source
from .limits import DEFAULT_LIMITS, Limits
from .mllm import Answers, InferRequest, InferResponse, InferTimings
from .rule import Reason, RuleDecision
from .scene import Agent, AgentAttributes, Ego, PlanPoint, PredictedPose, RuleParams, Scene

__all__ = [
    "DEFAULT_LIMITS",
    "Action",
    "Agent",
    "AgentAttributes",
    "Answers",
    "Category",
    "DecideRequest",
    "DecideResponse",
    "DecideTimings",
    "Ego",
    "FallbackReason",
    "InferRequest",
    "InferResponse",
    "InferTimings",
    "Limits",
    "Mode",
    "PlanPoint",
    "PredictedPose",
    "Reason",
    "RuleDecision",
    "RuleParams",
    "Scene",
    "Source",
]
