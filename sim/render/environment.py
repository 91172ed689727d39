"""What the camera sees besides the actors: weather, light and the scene around the road.

The paper's scenario annotation names weather (sunny, rainy, snowy, foggy), light (day,
night) and scene; the renderer draws each so the answers that talk about them are grounded
in pixels. The default (sunny, day, rural) is the simulator's original look.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["LIGHTS", "SCENES", "WEATHERS", "Environment"]

Weather = Literal["sunny", "rainy", "snowy", "foggy"]
Light = Literal["day", "night"]
SceneKind = Literal["urban", "rural"]
WEATHERS: tuple[Weather, ...] = ("sunny", "rainy", "snowy", "foggy")
LIGHTS: tuple[Light, ...] = ("day", "night")
SCENES: tuple[SceneKind, ...] = ("urban", "rural")


@dataclass(frozen=True)
class Environment:
    weather: Weather = "sunny"
    light: Light = "day"
    scene: SceneKind = "rural"  # urban: buildings behind the sidewalks; rural: open fields

    def __post_init__(self) -> None:
        for name, allowed in (("weather", WEATHERS), ("light", LIGHTS), ("scene", SCENES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, not {getattr(self, name)!r}")

    @property
    def night(self) -> bool:
        return self.light == "night"

    @property
    def visibility(self) -> float:
        """[m] distance at which fog (or heavy precipitation) hides about 63 % of contrast."""
        return {"sunny": 1e9, "rainy": 220.0, "snowy": 160.0, "foggy": 55.0}[self.weather]
