"""Other agents' future boxes on the rollout's time grid, for all agents at once.

An agent with a `prediction` follows it, interpolated linearly in time from its current
pose (t = 0) through the predicted poses; past the last predicted pose it goes on at the
last segment's velocity with the last heading. An agent without one moves by a kinematic
model from its state: constant acceleration along its heading (speed clamped at 0) and
constant yaw rate, integrated at each step's midpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from proto import Agent

__all__ = ["AgentRollout", "rollout_agents"]


@dataclass(frozen=True)
class AgentRollout:
    poses: np.ndarray  # (n_agents, n_times, 3) box-centre x, y, heading
    length: np.ndarray  # (n_agents,) [m]
    width: np.ndarray  # (n_agents,) [m]


def _kinematic(state: np.ndarray, times: np.ndarray) -> np.ndarray:
    """state (n, 6): x, y, heading, speed, acceleration, yaw_rate -> poses (n, n_times, 3)."""
    x0, y0, h0, v0, a, w = (state[:, i, None] for i in range(6))
    braking = a < -1e-6  # [m/s^2] tinier decelerations never stop within a horizon
    t_stop = np.divide(-v0, a, out=np.full_like(a, np.inf), where=braking)  # (n, 1) [s]
    t_eff = np.minimum(times[None, :], t_stop)  # (n, n_times) time spent moving
    arc = v0 * t_eff + 0.5 * a * t_eff**2  # distance along the path since t = 0
    dist = np.diff(arc, axis=1)  # (n, n_times - 1)
    poses = np.empty((len(state), len(times), 3))
    if w.any():
        h_mid = h0 + w * 0.5 * (times[1:] + times[:-1])  # (n, n_times - 1)
        poses[:, 0, 0], poses[:, 0, 1] = x0[:, 0], y0[:, 0]
        poses[:, 1:, 0] = x0 + np.cumsum(dist * np.cos(h_mid), axis=1)
        poses[:, 1:, 1] = y0 + np.cumsum(dist * np.sin(h_mid), axis=1)
    else:  # straight lines: the travelled arc along a fixed heading
        poses[..., 0] = x0 + arc * np.cos(h0)
        poses[..., 1] = y0 + arc * np.sin(h0)
    poses[..., 2] = h0 + w * times
    return poses


def _predicted(agents: list[Agent], times: np.ndarray) -> np.ndarray:
    """Interpolate predictions (with the current pose at t = 0) -> poses (n, n_times, 3)."""
    n = len(agents)
    count = np.array([1 + len(a.prediction or ()) for a in agents])  # knots per agent
    m = int(count.max())
    # packing from the models is per agent by necessity; everything after it is batched
    flat = np.array([(a.x, a.y, a.heading, 0.0) for a in agents] +
                    [(p.x, p.y, p.heading, p.t) for a in agents for p in a.prediction or ()])
    rows = np.concatenate([np.arange(n), np.repeat(np.arange(n), count - 1)])
    n_pred = count - 1
    first = np.repeat(np.cumsum(n_pred) - n_pred, n_pred)  # each agent's first flat index
    cols = np.concatenate([np.zeros(n, dtype=int), np.arange(n_pred.sum()) - first + 1])
    knot_t = np.full((n, m), np.inf)
    knots = np.zeros((n, m, 3))
    knot_t[rows, cols] = flat[:, 3]
    knots[rows, cols] = flat[:, :3]
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)  # padding is 0: harmless, never read
    # segment index per (agent, time): the last knot at or before t, kept off the final knot
    seg = np.sum(knot_t[:, :, None] <= times[None, None, :], axis=1) - 1  # (n, n_times)
    seg = np.clip(seg, 0, count[:, None] - 2)
    r = np.arange(n)[:, None]
    t0, t1 = knot_t[r, seg], knot_t[r, seg + 1]
    p0, p1 = knots[r, seg], knots[r, seg + 1]  # (n, n_times, 3)
    w = ((times[None, :] - t0) / (t1 - t0))[..., None]  # > 1 past the last knot: extrapolate
    poses = p0 + w * (p1 - p0)
    poses[..., 2] = p0[..., 2] + np.minimum(w[..., 0], 1.0) * (p1[..., 2] - p0[..., 2])
    return poses


def rollout_agents(agents: list[Agent], times: np.ndarray) -> AgentRollout:
    """Every agent's pose at each of `times` (s, starting at 0)."""
    n = len(agents)
    if n == 0:
        return AgentRollout(poses=np.zeros((0, len(times), 3)), length=np.zeros(0),
                            width=np.zeros(0))
    state = np.array([(a.x, a.y, a.heading, a.speed, a.acceleration, a.yaw_rate, a.length,
                       a.width, a.prediction is not None) for a in agents])  # (n, 9)
    has_pred = state[:, 8] > 0
    poses = np.empty((n, len(times), 3))
    if not has_pred.all():
        poses[~has_pred] = _kinematic(state[~has_pred, :6], times)
    if has_pred.any():
        poses[has_pred] = _predicted([a for a in agents if a.prediction is not None], times)
    return AgentRollout(poses=poses, length=state[:, 6], width=state[:, 7])
