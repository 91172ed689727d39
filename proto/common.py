"""Shared field types and closed enums of the wire contract.

Every number on the wire is finite (NaN and infinities are refused at parse time) and every
physical quantity carries its unit in the field's description.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field
from pydantic_core import PydanticUndefined

__all__ = [
    "MIN_TIME_STEP",
    "finite",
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

def finite(default: Any = PydanticUndefined, **constraints: Any) -> Any:
    """A field for a finite JSON number: NaN, infinities, strings and booleans are refused."""
    return Field(default, allow_inf_nan=False, strict=True, **constraints)


Finite = Annotated[float, finite()]
NonNegative = Annotated[float, finite(ge=0)]
Positive = Annotated[float, finite(gt=0)]
Size = Annotated[float, finite(gt=0, le=100, description="[m] box size")]
MIN_TIME_STEP = 1e-3  # [s] plan and prediction times lie at least this far apart (and from 0)
Time = Annotated[float, finite(ge=MIN_TIME_STEP, le=60,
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
