"""Road geometry: a straight multi-lane road along +x, optionally a four-way intersection.

Cross-section (y to the left, the ego drives +x in lane 0):

    y  15.25 ---- left sidewalk ----
       12.25 ==== curb =============
       10.5   lane 3  (oncoming, -x)
        7.0   lane 2  (oncoming, -x)
        5.25 ---- double yellow -----
        3.5   lane 1  (+x, left lane)
        0.0   lane 0  (+x, the ego's)
       -1.75 ---- edge line ---------
       -4.25  shoulder / parking strip
       -7.25 ---- right sidewalk ----

The intersection is a crossing road of four lanes along y, centred at `x_junction`; each arm
has a zebra crossing and the +x approach a stop line and a traffic light.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = ["Intersection", "Lane", "LightState", "Road", "TrafficLight"]

LightState = Literal["green", "yellow", "red"]
LANE_WIDTH = 3.5  # [m]


@dataclass(frozen=True)
class Lane:
    id: int
    y: float  # [m] centre line
    direction: int  # +1 drives +x, -1 drives -x
    width: float = LANE_WIDTH


@dataclass(frozen=True)
class TrafficLight:
    """A signal head facing traffic of `approach_heading`; `schedule` = [(t_from [s], state)]."""

    id: str
    x: float
    y: float
    approach_heading: float  # [rad] heading of the traffic it controls
    stop_line_x: float  # [m] for the +x approach (the ego's)
    schedule: tuple[tuple[float, LightState], ...] = ((0.0, "green"),)

    def state_at(self, t: float) -> LightState:
        state: LightState = self.schedule[0][1]
        for t_from, s in self.schedule:
            if t >= t_from:
                state = s
        return state


@dataclass(frozen=True)
class Intersection:
    x: float  # [m] centre of the crossing road
    half_width: float = 7.0  # [m] the crossing road spans x +- this
    crosswalk_width: float = 3.0  # [m]
    crosswalk_gap: float = 1.0  # [m] between the junction box and the crosswalk

    @property
    def crosswalk_x(self) -> tuple[float, float]:
        """[m] x range of the crosswalk on the ego's approach."""
        near = self.x - self.half_width - self.crosswalk_gap
        return near - self.crosswalk_width, near

    @property
    def stop_line_x(self) -> float:
        return self.crosswalk_x[0] - 1.0


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)  # (4, 2)


@dataclass(frozen=True)
class Road:
    x_min: float = -50.0
    x_max: float = 400.0
    lanes: tuple[Lane, ...] = (Lane(0, 0.0, 1), Lane(1, 3.5, 1), Lane(2, 7.0, -1),
                               Lane(3, 10.5, -1))
    shoulder_width: float = 2.5  # [m] right, parking strip
    sidewalk_width: float = 3.0  # [m]
    intersection: Intersection | None = None
    lights: tuple[TrafficLight, ...] = field(default=())

    @property
    def y_right_edge(self) -> float:
        return min(lane.y for lane in self.lanes) - LANE_WIDTH / 2

    @property
    def y_left_edge(self) -> float:
        return max(lane.y for lane in self.lanes) + LANE_WIDTH / 2

    @property
    def y_right_curb(self) -> float:
        return self.y_right_edge - self.shoulder_width

    @property
    def y_centre_line(self) -> float:
        fwd = [lane.y for lane in self.lanes if lane.direction > 0]
        return max(fwd) + LANE_WIDTH / 2

    def lane(self, lane_id: int) -> Lane:
        return self.lanes[lane_id]

    def lane_at(self, y: float) -> Lane | None:
        for lane in self.lanes:
            if abs(y - lane.y) <= lane.width / 2:
                return lane
        return None

    def light_for_ego(self) -> TrafficLight | None:
        return self.lights[0] if self.lights else None

    def drivable_polygons(self) -> list[np.ndarray]:
        """Exterior rings (n, 2) of the carriageway and shoulder (and the crossing road)."""
        polys = [_rect(self.x_min, self.x_max, self.y_right_curb, self.y_left_edge)]
        if self.intersection is not None:
            j = self.intersection
            polys.append(_rect(j.x - j.half_width, j.x + j.half_width, -200.0, 200.0))
        return polys

    def ground_polygons(self) -> list[tuple[str, np.ndarray]]:
        """Paint in drawing order: (kind, ring (n, 2)); kinds name the colour in the renderer."""
        out: list[tuple[str, np.ndarray]] = []
        x0, x1 = self.x_min, self.x_max
        yr, yl = self.y_right_curb, self.y_left_edge
        sw = self.sidewalk_width
        out.append(("sidewalk", _rect(x0, x1, yr - sw, yr)))
        out.append(("sidewalk", _rect(x0, x1, yl, yl + sw)))
        out.append(("shoulder", _rect(x0, x1, yr, self.y_right_edge)))
        out.append(("road", _rect(x0, x1, self.y_right_edge, yl)))
        j = self.intersection
        if j is not None:
            jx0, jx1 = j.x - j.half_width, j.x + j.half_width
            out.append(("sidewalk", _rect(jx0 - sw, jx0, -200.0, 200.0)))
            out.append(("sidewalk", _rect(jx1, jx1 + sw, -200.0, 200.0)))
            out.append(("road", _rect(jx0, jx1, -200.0, 200.0)))
            out.append(("road", _rect(jx0 - sw, jx1 + sw, yr, yl)))
        out.extend(self._markings())
        return out

    def _breaks(self) -> list[tuple[float, float]]:
        """x ranges where lane markings stop (the junction box and its crosswalks)."""
        j = self.intersection
        if j is None:
            return []
        margin = j.half_width + j.crosswalk_gap + j.crosswalk_width + 1.0
        return [(j.x - margin, j.x + margin)]

    def _markings(self) -> list[tuple[str, np.ndarray]]:
        out: list[tuple[str, np.ndarray]] = []
        segments = [(self.x_min, self.x_max)]
        for b0, b1 in self._breaks():
            segments = [(self.x_min, b0), (b1, self.x_max)]
        hw = 0.075  # [m] half line width
        for s0, s1 in segments:
            for y in (self.y_right_edge, self.y_left_edge):
                out.append(("marking", _rect(s0, s1, y - hw, y + hw)))
            yc = self.y_centre_line
            for dy in (-0.12, 0.12):
                out.append(("marking_yellow", _rect(s0, s1, yc + dy - hw, yc + dy + hw)))
            for a, b in zip(self.lanes, self.lanes[1:], strict=False):
                if a.direction != b.direction:
                    continue
                y = 0.5 * (a.y + b.y)
                for xs in np.arange(s0, s1 - 3.0, 12.0):  # 3 m dash, 9 m gap
                    out.append(("marking", _rect(xs, xs + 3.0, y - hw, y + hw)))
        j = self.intersection
        if j is not None:
            far = (2 * j.x - j.crosswalk_x[1], 2 * j.x - j.crosswalk_x[0])
            for cx0, cx1 in (j.crosswalk_x, far):
                for ys in np.arange(self.y_right_edge, self.y_left_edge - 0.3, 1.0):
                    out.append(("marking", _rect(cx0, cx1, ys + 0.25, ys + 0.75)))
            out.append(("marking", _rect(j.stop_line_x - 0.4, j.stop_line_x,
                                         self.y_right_edge, self.y_centre_line)))
        return out
