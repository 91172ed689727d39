"""Shared field types and closed enums of the wire contract.

Every number on the wire is finite (NaN and infinities are refused at parse time) and every
physical quantity carries its unit in the field's description.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "MIN_TIME_STEP",
    "Action",
    "Category",
    "Finite",
    "Mode",
    "NonNegative",
    "Positive",
    "Size",
    "StrictModel",
    "Time",
]

Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Size = Annotated[float, Field(gt=0, le=100, allow_inf_nan=False, description="[m] box size")]
MIN_TIME_STEP = 1e-3  # [s] plan and prediction times lie at least this far apart (and from 0)
Time = Annotated[float, Field(ge=MIN_TIME_STEP, le=60, allow_inf_nan=False,
                              description="[s] from now, at least 1 ms ahead")]


class StrictModel(BaseModel):
    """Base of every wire message: unknown keys are refused so that a typo never defaults."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Action(StrEnum):
    """The paper's three meta-actions."""

    NORMAL = "normal"
    EARLY_WARNING = "early_warning"
    EMERGENCY_BRAKING = "emergency_braking"


class Category(StrEnum):
    VEHICLE = "vehicle"
    PEDESTRIAN = "pedestrian"
    CYCLIST = "cyclist"
    STATIC = "static"


class Mode(StrEnum):
    """MLLM inference modes: three rounds, the decision round only, or one forward pass."""

    FULL = "full"
    DECISION = "decision"
    SIGNAL = "signal"
