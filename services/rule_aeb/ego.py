"""Ego rollout: a kinematic bicycle model tracking the AD model's plan.

The state is referenced at the rear axle, placed `wheelbase / 2` behind the box centre
(equal overhangs). Each step the ego

- steers by pure pursuit towards the point `max(min_lookahead, speed * lookahead_time)`
  ahead on the planned path (the plan's centre points shifted back to the rear axle), with
  the steering angle and its rate clipped;
- accelerates to track the plan's timing: the planned arc position s_ref(t) (distance
  along the path, interpolated in time) with a critically damped law
  a = a_ref + 2w (v_ref - v) + w^2 (s_ref - s), clipped to [-max_decel, max_accel],
  speed never below 0 (no reversing);
- moves along the exact arc of constant curvature tan(steer) / wheelbase for one step.

A plan already matched by the ego (straight, constant speed) is reproduced exactly. Beyond
its last point the path goes straight on and the speed stays at the last segment's.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from proto import Scene

from .config import RuleConfig

__all__ = ["EgoRollout", "rollout_ego"]

@dataclass(frozen=True)
class EgoRollout:
    poses: np.ndarray  # (n_steps + 1, 3) box-centre x, y, heading at t = 0, dt, ..., horizon
    speeds: np.ndarray  # (n_steps + 1,) [m/s]
    times: np.ndarray  # (n_steps + 1,) [s]
    length: float
    width: float


_EXTENSION_SEGMENTS = 3  # path continued past the plan's end, for the lookahead


def _extend(cx: list[float], cy: list[float]) -> None:
    """Continue the path past its end by repeating its last segment, turned by the angle
    between its last two segments (so a turn keeps turning and a straight goes on)."""
    if len(cx) < 2:
        return
    dx, dy = cx[-1] - cx[-2], cy[-1] - cy[-2]
    if dx * dx + dy * dy < 1e-12:
        return
    turn = 0.0
    if len(cx) >= 3:
        px, py = cx[-2] - cx[-3], cy[-2] - cy[-3]
        if px * px + py * py > 1e-12:
            turn = math.atan2(px * dy - py * dx, px * dx + py * dy)
    cos_t, sin_t = math.cos(turn), math.sin(turn)
    for _ in range(_EXTENSION_SEGMENTS):
        dx, dy = cos_t * dx - sin_t * dy, sin_t * dx + cos_t * dy
        cx.append(cx[-1] + dx)
        cy.append(cy[-1] + dy)


def _planned_path(scene: Scene, half_wheelbase: float) -> tuple[list[float], list[float],
                                                                 list[float], list[float]]:
    """Rear-axle path points (xs, ys), their arc lengths, and the plan's times (with t = 0).

    Plain Python: a plan has a handful of points, for which numpy's per-call cost dominates.
    """
    ego = scene.ego
    cx = [ego.x] + [p.x for p in scene.plan]
    cy = [ego.y] + [p.y for p in scene.plan]
    times = [0.0] + [p.t for p in scene.plan]
    _extend(cx, cy)
    # tangent heading at each point: the ego's own, then each arriving segment's (or the
    # previous heading where the plan stands still)
    heading = ego.heading
    xs = [cx[0] - half_wheelbase * math.cos(heading)]
    ys = [cy[0] - half_wheelbase * math.sin(heading)]
    for i in range(1, len(cx)):
        dx, dy = cx[i] - cx[i - 1], cy[i] - cy[i - 1]
        if dx * dx + dy * dy > 1e-12:
            heading = math.atan2(dy, dx)
        xs.append(cx[i] - half_wheelbase * math.cos(heading))
        ys.append(cy[i] - half_wheelbase * math.sin(heading))
    arc = [0.0]
    for i in range(1, len(xs)):
        arc.append(arc[-1] + math.hypot(xs[i] - xs[i - 1], ys[i] - ys[i - 1]))
    return xs, ys, arc, times


class _Path:
    """The rear-axle path as plain lists, for the scalar per-step loop (no numpy per call)."""

    def __init__(self, xs: list[float], ys: list[float], arc: list[float]) -> None:
        self.xs, self.ys, self.arc = xs, ys, arc
        last = len(arc) - 1
        first = last - 1
        while first > 0 and arc[last] - arc[first] < 1e-6:
            first -= 1
        span = arc[last] - arc[first]
        self.end_dir = ((0.0, 0.0) if span < 1e-6 else
                        ((xs[last] - xs[first]) / span, (ys[last] - ys[first]) / span))

    def point_at(self, s: float) -> tuple[float, float]:
        """The path point at arc length s, going straight on past the end."""
        arc = self.arc
        if s >= arc[-1]:
            extra = s - arc[-1]
            return self.xs[-1] + self.end_dir[0] * extra, self.ys[-1] + self.end_dir[1] * extra
        i = max(1, bisect.bisect_right(arc, s))
        span = arc[i] - arc[i - 1]
        w = 0.0 if span < 1e-9 else (s - arc[i - 1]) / span
        return (self.xs[i - 1] + w * (self.xs[i] - self.xs[i - 1]),
                self.ys[i - 1] + w * (self.ys[i] - self.ys[i - 1]))


def _pure_pursuit(x: float, y: float, heading: float, target: tuple[float, float],
                  wheelbase: float) -> float:
    dx, dy = target[0] - x, target[1] - y
    dist = math.hypot(dx, dy)
    if dist < 1e-6:
        return 0.0
    alpha = math.atan2(dy, dx) - heading
    return math.atan2(2.0 * wheelbase * math.sin(alpha), dist)


def _reference(arc: list[float], times: list[float], n: int, dt: float
               ) -> tuple[list[float], list[float]]:
    """Planned arc position and speed at t = 0, dt, ..., n dt (straight on past the end)."""
    seg_v = [(arc[i + 1] - arc[i]) / (times[i + 1] - times[i]) for i in range(len(arc) - 1)]
    s_ref, v_ref = [], []
    k = 0
    for step in range(n + 1):
        t = step * dt
        while k + 1 < len(seg_v) and times[k + 1] <= t:
            k += 1
        s_ref.append(arc[k] + seg_v[k] * (t - times[k]))
        v_ref.append(seg_v[k])
    return s_ref, v_ref


def rollout_ego(scene: Scene, config: RuleConfig) -> EgoRollout:
    """Roll the ego out along its plan for `config.n_steps` steps of `config.dt`."""
    ego = scene.ego
    wheelbase = ego.wheelbase if ego.wheelbase is not None else config.wheelbase_ratio * ego.length
    half_wb = 0.5 * wheelbase
    xs, ys, arc, plan_times = _planned_path(scene, half_wb)
    dt, n = config.dt, config.n_steps
    x, y = xs[0], ys[0]
    heading, v, s = ego.heading, ego.speed, 0.0
    lane = _Path(xs, ys, arc)
    s_ref, v_ref = _reference(arc[:len(plan_times)], plan_times, n, dt)
    a_ref = [(v_ref[k + 1] - v_ref[k]) / dt for k in range(n)]

    min_look, look_time = config.min_lookahead, config.lookahead_time
    max_steer, max_accel, max_decel = config.max_steer, config.max_accel, config.max_decel

    def steer_command(v_now: float, s_now: float) -> float:
        lookahead = v_now * look_time
        delta = _pure_pursuit(x, y, heading, lane.point_at(s_now + (
            lookahead if lookahead > min_look else min_look)), wheelbase)
        return max_steer if delta > max_steer else -max_steer if delta < -max_steer else delta

    steer = steer_command(v, s)  # assume the ego is already following its plan
    out = [(ego.x, ego.y, ego.heading, v)]
    max_dsteer = config.max_steer_rate * dt
    omega = config.speed_gain
    cos, sin, tan = math.cos, math.sin, math.tan
    for k in range(n):
        a = a_ref[k] + 2 * omega * (v_ref[k] - v) + omega * omega * (s_ref[k] - s)
        a = max_accel if a > max_accel else -max_decel if a < -max_decel else a
        if v + a * dt < 0.0:  # stop within the step instead of reversing
            ds = v * v / (2 * -a) if a < 0 else 0.0
            v_new = 0.0
        else:
            ds = v * dt + 0.5 * a * dt * dt
            v_new = v + a * dt
        turn = steer_command(v, s) - steer
        steer += max_dsteer if turn > max_dsteer else -max_dsteer if turn < -max_dsteer else turn
        curvature = tan(steer) / wheelbase
        dtheta = curvature * ds
        if -1e-9 < dtheta < 1e-9:
            x += ds * cos(heading)
            y += ds * sin(heading)
        else:
            x += (sin(heading + dtheta) - sin(heading)) / curvature
            y -= (cos(heading + dtheta) - cos(heading)) / curvature
        heading += dtheta
        s += ds
        v = v_new
        out.append((x + half_wb * cos(heading), y + half_wb * sin(heading), heading, v))
    state = np.array(out)  # (n + 1, 4)
    times = np.arange(n + 1) * dt
    return EgoRollout(poses=state[:, :3], speeds=state[:, 3], times=times,
                      length=ego.length, width=ego.width)
