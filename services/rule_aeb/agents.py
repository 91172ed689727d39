"""Other agents' future boxes on the rollout's time grid, for all agents at once.

An agent with a `prediction` follows it, interpolated linearly in time from its current
pose (t = 0) through the predicted poses; past the last predicted pose it goes on at the
last segment's velocity with the last heading. An agent without one moves by a kinematic
model from its state: constant acceleration along its heading (speed clamped at 0) and
constant yaw rate, integrated at each step's midpoint.
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Iterable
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


def _interpolate(knot_t: np.ndarray, knots: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Agents sharing knot times (m,) with knots (n, m, 3) -> poses (n, n_times, 3)."""
    seg = np.clip(np.searchsorted(knot_t, times, side="right") - 1, 0, len(knot_t) - 2)
    t0, t1 = knot_t[seg], knot_t[seg + 1]  # (n_times,)
    w = (times - t0) / (t1 - t0)  # > 1 past the last knot: extrapolate
    p0, p1 = knots[:, seg], knots[:, seg + 1]  # (n, n_times, 3)
    poses = p0 + w[None, :, None] * (p1 - p0)
    poses[..., 2] = p0[..., 2] + np.minimum(w, 1.0)[None, :] * (p1[..., 2] - p0[..., 2])
    return poses


_POSE = operator.attrgetter("x", "y", "heading")
_STATE = operator.attrgetter("x", "y", "heading", "speed", "acceleration", "yaw_rate", "length",
                             "width")
_T = operator.attrgetter("t")


def _poses_of(items: Iterable[object]) -> np.ndarray:
    """(x, y, heading) of model objects -> (n, 3); attrgetter + fromiter is the fastest."""
    return np.fromiter(itertools.chain.from_iterable(map(_POSE, items)), float).reshape(-1, 3)


def _predicted(agents: list[Agent], now: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Interpolate predictions from the current poses `now` (n, 3) at t = 0 -> poses
    (n, n_times, 3).

    Agents are batched by their prediction's time stamps: a motion head gives every agent
    the same ones (VAD / UniAD: 6 at 0.5 s), so there is usually a single batch.
    """
    poses = np.empty((len(agents), len(times), 3))
    groups: dict[tuple[float, ...], list[int]] = {}
    for i, agent in enumerate(agents):
        groups.setdefault(tuple(map(_T, agent.prediction or ())), []).append(i)
    for stamps, members in groups.items():
        group = [agents[i] for i in members]
        knots = np.empty((len(members), 1 + len(stamps), 3))
        knots[:, 0] = now[members]
        knots[:, 1:] = _poses_of(itertools.chain.from_iterable(
            a.prediction or () for a in group)).reshape(len(members), len(stamps), 3)
        turn = np.diff(knots[..., 2], axis=1)  # unwrap: each turn taken the short way
        knots[:, 1:, 2] = knots[:, :1, 2] + np.cumsum((turn + np.pi) % (2 * np.pi) - np.pi,
                                                      axis=1)
        poses[members] = _interpolate(np.array((0.0, *stamps)), knots, times)
    return poses


def rollout_agents(agents: list[Agent], times: np.ndarray) -> AgentRollout:
    """Every agent's pose at each of `times` (s, starting at 0)."""
    n = len(agents)
    if n == 0:
        return AgentRollout(poses=np.zeros((0, len(times), 3)), length=np.zeros(0),
                            width=np.zeros(0))
    state = np.fromiter(itertools.chain.from_iterable(map(_STATE, agents)), float,
                        count=8 * n).reshape(n, 8)
    has_pred = np.array([a.prediction is not None for a in agents])
    poses = np.empty((n, len(times), 3))
    if not has_pred.all():
        poses[~has_pred] = _kinematic(state[~has_pred, :6], times)
    if has_pred.any():
        poses[has_pred] = _predicted([a for a in agents if a.prediction is not None],
                                     state[has_pred, :3], times)
    return AgentRollout(poses=poses, length=state[:, 6], width=state[:, 7])
