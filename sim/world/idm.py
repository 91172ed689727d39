"""Intelligent Driver Model (Treiber, Hennecke, Helbing 2000): car-following acceleration."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["IDMParams", "idm_accel"]


class IDMParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    a_max: float = Field(1.5, gt=0, description="[m/s^2] maximum acceleration")
    b_comf: float = Field(2.0, gt=0, description="[m/s^2] comfortable deceleration")
    time_headway: float = Field(1.5, gt=0, description="[s] desired time gap T")
    s0: float = Field(2.0, ge=0, description="[m] jam distance")
    delta: float = Field(4.0, gt=0, description="[-] acceleration exponent")


def idm_accel(speed: float, desired_speed: float, gap: float | None, lead_speed: float,
              params: IDMParams | None = None) -> float:
    """[m/s^2] IDM acceleration; `gap` [m] bumper to bumper, None for a free road."""
    p = params or IDMParams()
    free = 1.0 - (speed / max(desired_speed, 0.1)) ** p.delta
    if gap is None:
        return p.a_max * free
    s_star = p.s0 + max(0.0, speed * p.time_headway
                        + speed * (speed - lead_speed) / (2.0 * math.sqrt(p.a_max * p.b_comf)))
    return p.a_max * (free - (s_star / max(gap, 0.1)) ** 2)
