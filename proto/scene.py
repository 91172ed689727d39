"""The scene: what the AD stack sends the rule-based AEB (`POST /v1/assess`)."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Annotated, Literal

import shapely
from pydantic import Field, ValidationInfo, field_validator, model_validator

from .common import (
    MIN_TIME_STEP,
    Category,
    Size,
    StrictModel,
    Time,
    finite,
)
from .limits import (
    AGENTS_CEILING,
    POINTS_CEILING,
    POLYGONS_CEILING,
    VERTICES_CEILING,
    check_cap,
)

__all__ = [
    "Agent",
    "AgentAttributes",
    "Ego",
    "PlanPoint",
    "PredictedPose",
    "RuleParams",
    "Scene",
    "ring_polygon",
]

Heading = Annotated[float, finite(ge=-100.0, le=100.0,
                                 description="[rad] counter-clockwise from +x")]
Coordinate = Annotated[float, finite(ge=-1e5, le=1e5, description="[m]")]
# polygon vertices lie within the same +-100 km as every other position (farther ones
# overflow GEOS's area and validity arithmetic, and mean nothing to a 10 s rollout)
Vertex = Annotated[list[Coordinate], Field(min_length=2, max_length=2, description="[m] (x, y)")]
Ring = Annotated[list[Vertex], Field(min_length=3, max_length=VERTICES_CEILING, fail_fast=True,
                                     description="exterior ring, >= 3 vertices")]
Speed = Annotated[float, finite(ge=0, le=100, description="[m/s]")]
Accel = Annotated[float, finite(ge=-50, le=50, description="[m/s^2]")]
# TTC bounds and the emergency time: beyond 5 s no AEB rule applies (NCAP warns at 1.7 s), and
# the projection offsets they imply (up to 5 s / dt) bound the work of one request
TtcBound = Annotated[float, finite(gt=0, le=5.0)]


def _ring(ring: Sequence[Sequence[float]]) -> tuple[shapely.Polygon, str | None]:
    """A ring's polygon, and why it is not a simple ring with an area (None: it is). Cached
    by its vertices: a map's drivable area recurs request after request, and building and
    checking it costs more than the rest of the scene's validation. Shapely geometries are
    immutable, so one polygon serves every request that names the same ring."""
    return _ring_of_vertices(tuple(map(tuple, ring)))


@functools.lru_cache(maxsize=256)
def _ring_of_vertices(vertices: tuple[tuple[float, ...], ...]
                      ) -> tuple[shapely.Polygon, str | None]:
    polygon = shapely.polygons(vertices)
    if not shapely.is_valid(polygon) or shapely.area(polygon) <= 0.0:
        return polygon, shapely.is_valid_reason(polygon)
    return polygon, None


def ring_polygon(ring: Sequence[Sequence[float]]) -> shapely.Polygon:
    """The polygon of a drivable-area ring (x, y vertices), as validation built it."""
    return _ring(ring)[0]


def _strictly_increasing(times: list[float], what: str) -> None:
    for earlier, later in zip(times, times[1:], strict=False):
        if later - earlier < MIN_TIME_STEP * (1 - 1e-9):  # 1 ms spacing survives rounding
            raise ValueError(f"{what} times must increase by at least {MIN_TIME_STEP} s "
                             f"({earlier} then {later})")


class Ego(StrictModel):
    x: Coordinate = 0.0
    y: Coordinate = 0.0
    heading: Heading = 0.0
    speed: Speed
    acceleration: Accel = 0.0
    length: Size = 4.9
    width: Size = 1.9
    wheelbase: Size | None = Field(None, description="[m] default: 0.6 x length")

    @model_validator(mode="after")
    def _wheelbase_fits(self) -> Ego:
        if self.wheelbase is not None and self.wheelbase >= self.length:
            raise ValueError(f"wheelbase ({self.wheelbase} m) must be shorter than length "
                             f"({self.length} m)")
        return self


class PredictedPose(StrictModel):
    t: Time
    x: Coordinate
    y: Coordinate
    heading: Heading


class AgentAttributes(StrictModel):
    color: str | None = Field(None, max_length=32, description="used in the AEB-Prompt")
    label: str | None = Field(None, max_length=32,
                              description="finer category for the AEB-Prompt, e.g. truck, child")


class Agent(StrictModel):
    id: str = Field(min_length=1, max_length=64)
    category: Category
    x: Coordinate
    y: Coordinate
    heading: Heading
    speed: Speed = 0.0
    acceleration: Accel = 0.0
    yaw_rate: Annotated[float, finite(ge=-10, le=10)] = Field(
        0.0, description="[rad/s]")
    length: Size
    width: Size
    attributes: AgentAttributes | None = None
    prediction: list[PredictedPose] | None = Field(
        None, min_length=1, max_length=POINTS_CEILING, fail_fast=True,
        description="future poses; without it the agent moves kinematically")

    @field_validator("prediction")
    @classmethod
    def _prediction_ok(cls, value: list[PredictedPose] | None,
                       info: ValidationInfo) -> list[PredictedPose] | None:
        check_cap(value, info, "max_prediction_points")
        if value is not None:
            _strictly_increasing([p.t for p in value], "prediction")
        return value


class PlanPoint(StrictModel):
    t: Time
    x: Coordinate
    y: Coordinate
    heading: Heading | None = None


class RuleParams(StrictModel):
    """Per-request overrides of the rule service's configuration; unset means the default."""

    dt: Annotated[float, finite(ge=0.05, le=1.0)] | None = Field(
        None, description="[s] rollout step (at most 200 steps over a 10 s horizon)")
    horizon: Annotated[float, finite(gt=0, le=10.0)] | None = Field(
        None, description="[s] rollout horizon")
    policy: Literal["paper", "graded"] | None = Field(
        None, description="paper: Algorithm 1 (brake iff any trigger); graded: three actions")
    ttc_threshold: TtcBound | None = Field(None, description="[s] t_threshold of Algorithm 1")
    warning_ttc: TtcBound | None = Field(None, description="[s] looser TTC for early warning")
    emergency_time: TtcBound | None = Field(
        None, description="[s] graded: brake when the infraction is at most this far ahead")
    brake_on_drivable_area_exit: Annotated[bool, Field(strict=True)] | None = Field(
        None, description="brake when the plan leaves the drivable area (JSON true or false)")


class Scene(StrictModel):
    ego: Ego
    agents: list[Agent] = Field(default_factory=list, max_length=AGENTS_CEILING, fail_fast=True)
    plan: list[PlanPoint] = Field(min_length=1, max_length=POINTS_CEILING, fail_fast=True,
                                  description="the AD model's planned waypoints")
    drivable_area: list[Ring] | None = Field(None, max_length=POLYGONS_CEILING, fail_fast=True,
                                             description="polygons (exterior rings)")
    params: RuleParams | None = None

    @field_validator("agents")
    @classmethod
    def _agents_ok(cls, value: list[Agent], info: ValidationInfo) -> list[Agent]:
        check_cap(value, info, "max_agents")
        ids = [a.id for a in value]
        if len(set(ids)) != len(ids):
            raise ValueError("agent ids must be unique")
        return value

    @field_validator("plan")
    @classmethod
    def _plan_ok(cls, value: list[PlanPoint], info: ValidationInfo) -> list[PlanPoint]:
        check_cap(value, info, "max_plan_points")
        _strictly_increasing([p.t for p in value], "plan")
        return value

    @field_validator("drivable_area")
    @classmethod
    def _area_ok(cls, value: list[list[list[float]]] | None,
                 info: ValidationInfo) -> list[list[list[float]]] | None:
        """Simple rings with an area only: repairing a self-intersecting ring costs time that
        grows steeply with its vertices, and a degenerate one would hide every agent."""
        if value is None:
            return value
        check_cap(value, info, "max_polygons")
        for i, ring in enumerate(value):
            check_cap(ring, info, "max_polygon_vertices")
            _, invalid = _ring(ring)
            if invalid is not None:
                raise ValueError(f"polygon {i} is not a simple ring with an area: {invalid}")
        return value
