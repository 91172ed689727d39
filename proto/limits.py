"""Caps on list sizes and frames: the one declaration, nested as `limits` in every service's
settings (flags `--max-agents` ..., environment `DUAL_AEB_<SERVICE>_LIMITS__MAX_AGENTS` ...).

A service passes its own `Limits` in the pydantic validation context
(`Model.model_validate_json(body, context={"limits": limits})`); without one the defaults
below apply. Caps bound the work one request can cause, so they are part of the contract's
"nothing a client sends may crash the service".

A configured cap is checked once its list has been validated. Above every cap stands a
ceiling (`*_CEILING`), declared on the list itself (`max_length`), which pydantic checks
before it validates the items: a list far past any cap is then one error, and costs no more
to refuse than its parsing, however many invalid items it holds. A cap may not exceed its
ceiling.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo

__all__ = ["AGENTS_CEILING", "DEFAULT_LIMITS", "POINTS_CEILING", "POLYGONS_CEILING",
           "VERTICES_CEILING", "Limits", "check_cap"]

AGENTS_CEILING = 4096  # agents per scene
POINTS_CEILING = 1024  # plan waypoints, and points per prediction
POLYGONS_CEILING = 1024  # drivable-area polygons
VERTICES_CEILING = 65536  # vertices per polygon


class Limits(BaseModel):
    """What one request may hold: the work it can cause is bounded by these."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_agents: int = Field(256, ge=0, le=AGENTS_CEILING, description="agents per scene")
    max_plan_points: int = Field(64, ge=1, le=POINTS_CEILING, description="plan waypoints")
    max_prediction_points: int = Field(64, ge=1, le=POINTS_CEILING,
                                       description="points per agent prediction")
    max_polygons: int = Field(64, ge=0, le=POLYGONS_CEILING,
                              description="drivable-area polygons")
    max_polygon_vertices: int = Field(1024, ge=3, le=VERTICES_CEILING,
                                      description="vertices per polygon")
    max_frames: int = Field(16, ge=1, description="frames per MLLM window (the paper's "
                            "windows: 5; MM-AU uses 10)")
    max_frame_bytes: int = Field(2_000_000, ge=1, description="[bytes] one base64 frame")
    max_frame_pixels: int = Field(2560 * 1600, ge=1, description="[pixels] width x height of "
                                  "one frame: decompression bombs, and decode time "
                                  "(Bench2Drive's front camera is 1600 x 900)")
    max_text_chars: int = Field(4000, ge=1, description="AEB-Prompt and id lengths")


DEFAULT_LIMITS = Limits()


def check_cap(values: Any, info: ValidationInfo, cap_name: str) -> Any:
    """Raise when `values` is longer than the context's (or the default) cap `cap_name`."""
    limits = (info.context or {}).get("limits", DEFAULT_LIMITS)
    cap = getattr(limits, cap_name)
    if values is not None and len(values) > cap:
        raise ValueError(f"at most {cap} items allowed ({cap_name}), got {len(values)}")
    return values
