"""A lane-keeping planner that follows a perceived lead: the AD model AEB protects.

Its blind spots, on purpose (documented per scenario in docs/sim.md):

- like a radar ACC it follows only vehicles it has *seen moving* (speed above
  `moving_threshold`); a vehicle stationary since first sight (Euro NCAP CCRs, a parked
  truck) is ignored;
- its braking authority is that of an ACC, `min_accel` = -3.5 m/s^2 (ISO 15622 allows about
  that); a hard-braking lead (CCRb, 6 m/s^2) or a fast closing speed (CCRm at 70-80 km/h)
  outruns it;
- pedestrians and cyclists are never leads; it yields only to a VRU already inside its lane
  and within `vru_yield_range`, at comfort deceleration: crossing VRUs are seen too late.

It emits 6 waypoints at 0.5 s (VAD / UniAD / Bench2Drive) in the world frame and an
acceleration and steering command. `to_scene` writes the proto.Scene in the ego frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

import proto
from sim.world import EgoState, IDMParams, idm_accel

from .perception import Detection

__all__ = ["PlanOutput", "Planner", "PlannerConfig", "to_scene"]


class PlannerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    max_accel: float = Field(2.0, gt=0, description="[m/s^2]")
    min_accel: float = Field(-3.5, lt=0, description="[m/s^2] ACC braking authority (ISO 15622)")
    idm: IDMParams = Field(default_factory=lambda: IDMParams(a_max=2.0, b_comf=2.5,
                                                             time_headway=1.0, s0=2.0))
    moving_threshold: float = Field(2.0, ge=0, description="[m/s] a lead must once move faster")
    lead_categories: tuple[str, ...] = ("vehicle",)
    vru_yield_range: float = Field(12.0, ge=0, description="[m] ahead, VRU inside the lane")
    lane_margin: float = Field(0.2, description="[m] lateral overlap needed to be 'in lane'")
    light_decel: float = Field(3.0, gt=0, description="[m/s^2] comfort stop at a red light")
    lookahead: float = Field(10.0, gt=0, description="[m] pure-pursuit lookahead")
    n_points: int = Field(6, ge=1, description="waypoints")
    point_dt: float = Field(0.5, gt=0, description="[s] between waypoints")


@dataclass(frozen=True)
class PlanOutput:
    accel: float  # [m/s^2]
    steer: float  # [rad]
    waypoints: tuple[tuple[float, float, float, float], ...]  # (t, x, y, heading) world frame
    lead_id: str | None
    reason: str  # cruise, follow, yield_vru, red_light


class Planner:
    def __init__(self, cruise_speed: float, lane_y: float = 0.0, lane_width: float = 3.5,
                 config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        self.cruise_speed = cruise_speed  # [m/s]
        self.lane_y = lane_y
        self.lane_width = lane_width
        self._seen_moving: set[str] = set()

    def _in_lane(self, d: Detection, extra: float = 0.0) -> bool:
        half = self.lane_width / 2 + d.width / 2 - self.config.lane_margin + extra
        return abs(d.y - self.lane_y) < half

    def plan(self, ego: EgoState, detections: list[Detection], light_state: str | None = None,
             stop_line_x: float | None = None) -> PlanOutput:
        cfg = self.config
        for d in detections:
            if d.speed > cfg.moving_threshold:
                self._seen_moving.add(d.id)
        front = ego.x + ego.length / 2
        lead: Detection | None = None
        lead_gap = math.inf
        for d in detections:
            if d.category not in cfg.lead_categories or d.id not in self._seen_moving:
                continue
            gap = d.x - d.length / 2 - front
            if gap > -1.0 and self._in_lane(d) and gap < lead_gap:
                lead, lead_gap = d, max(gap, 0.1)
        accel = idm_accel(ego.speed, self.cruise_speed, lead_gap if lead else None,
                          lead.speed * math.cos(lead.heading) if lead else 0.0, cfg.idm)
        reason = "follow" if lead else "cruise"
        for d in detections:  # late yield to a VRU already in the lane
            if d.category not in ("pedestrian", "cyclist") or not self._in_lane(d, -d.width / 2):
                continue
            gap = d.x - d.width / 2 - front
            if 0.0 < gap < cfg.vru_yield_range:
                need = -ego.speed ** 2 / (2 * max(gap - 1.5, 0.3))
                if need < accel:
                    accel, reason, lead = need, "yield_vru", d
        if light_state in ("red", "yellow") and stop_line_x is not None:
            gap = stop_line_x - front
            stop_dist = ego.speed ** 2 / (2 * cfg.light_decel)
            if 0.0 < gap < stop_dist + 15.0:
                need = -ego.speed ** 2 / (2 * max(gap - 0.5, 0.3))
                if need < accel:
                    accel, reason = need, "red_light"
        accel = min(max(accel, cfg.min_accel), cfg.max_accel)
        alpha = math.atan2(self.lane_y - ego.y, cfg.lookahead) - ego.heading
        steer = math.atan2(2.0 * ego.wheelbase * math.sin(alpha), cfg.lookahead)
        return PlanOutput(accel, steer, self._rollout(ego, accel), lead.id if lead else None,
                          reason)

    def _rollout(self, ego: EgoState,
                 accel: float) -> tuple[tuple[float, float, float, float], ...]:
        """Waypoints of the ego's centre at constant `accel`, converging on the lane centre."""
        cfg = self.config
        pts = []
        for k in range(1, cfg.n_points + 1):
            t = k * cfg.point_dt
            v_end = min(max(ego.speed + accel * t, 0.0), max(self.cruise_speed, ego.speed))
            if accel != 0.0:
                t_sat = min(t, abs((v_end - ego.speed) / accel))
            else:
                t_sat = t
            s = ego.speed * t_sat + 0.5 * accel * t_sat ** 2 + v_end * (t - t_sat)
            s = max(s, 0.01 * k)  # strictly increasing in time, even when stopped
            blend = min(1.0, s / cfg.lookahead)
            y = ego.y + (self.lane_y - ego.y) * blend
            pts.append((t, ego.x + s, y, 0.0))
        return tuple(pts)


def _colour_attr(d: Detection) -> proto.AgentAttributes:
    return proto.AgentAttributes(color=d.color, label=d.label)


def to_scene(ego: EgoState, detections: list[Detection], plan: PlanOutput,
             params: proto.RuleParams | None = None) -> proto.Scene:
    """The AD stack's output as the rule AEB's Scene, in the ego frame (x forward, y left)."""
    c, s = math.cos(ego.heading), math.sin(ego.heading)

    def to_ego(x: float, y: float) -> tuple[float, float]:
        dx, dy = x - ego.x, y - ego.y
        return dx * c + dy * s, -dx * s + dy * c

    def wrap(a: float) -> float:
        return (a + math.pi) % (2 * math.pi) - math.pi

    agents = []
    for d in detections:
        x, y = to_ego(d.x, d.y)
        agents.append(proto.Agent(
            id=d.id, category=proto.Category(d.category if d.category != "static" else "static"),
            x=x, y=y, heading=wrap(d.heading - ego.heading), speed=min(d.speed, 100.0),
            length=d.length, width=d.width, attributes=_colour_attr(d)))
    plan_pts = []
    for t, x, y, _ in plan.waypoints:
        px, py = to_ego(x, y)
        plan_pts.append(proto.PlanPoint(t=t, x=px, y=py))
    return proto.Scene(
        ego=proto.Ego(x=0.0, y=0.0, heading=0.0, speed=min(ego.speed, 100.0),
                      acceleration=max(min(ego.accel, 50.0), -50.0), length=ego.length,
                      width=ego.width, wheelbase=ego.wheelbase),
        agents=agents, plan=plan_pts, params=params)
