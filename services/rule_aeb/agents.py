"""Other agents' future boxes on the rollout's time grid, for all agents at once.

An agent with a `prediction` follows it, interpolated linearly in time from its current
pose (t = 0) through the predicted poses; past the last predicted pose it goes on at the
last segment's velocity with the last heading. An agent without one moves by a kinematic
model from its state: constant acceleration along its heading (speed clamped at 0) and
constant yaw rate, integrated at each step's midpoint.

The models are packed into arrays once (`pack_agents`); `reach_bounds` gives every agent a
conservative bounding box over the whole rollout without rolling it out, so that only the
agents that can come near the ego are rolled out at all (the broad phase).
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from proto import Agent

__all__ = ["AgentRollout", "AgentTable", "pack_agents", "reach_bounds", "rollout_agents",
           "rollout_table"]


class StateIdx(IntEnum):
    X = 0
    Y = 1
    HEADING = 2
    SPEED = 3
    ACCEL = 4
    YAW_RATE = 5
    LENGTH = 6
    WIDTH = 7


@dataclass(frozen=True)
class PredictionGroup:
    """Agents whose predictions share time stamps (a motion head gives all the same)."""

    members: np.ndarray  # (k,) agent indices
    knot_t: np.ndarray  # (m,) [s] knot times, 0 first
    knots: np.ndarray  # (k, m, 3) x, y, unwrapped heading


@dataclass(frozen=True)
class AgentTable:
    state: np.ndarray  # (n_agents, 8) indexed by StateIdx
    predicted: np.ndarray  # (n_agents,) bool
    groups: tuple[PredictionGroup, ...]


@dataclass(frozen=True)
class AgentRollout:
    poses: np.ndarray  # (n_agents, n_times, 3) box-centre x, y, heading
    length: np.ndarray  # (n_agents,) [m]
    width: np.ndarray  # (n_agents,) [m]


_STATE = operator.attrgetter("x", "y", "heading", "speed", "acceleration", "yaw_rate", "length",
                             "width")
_POSE = operator.attrgetter("x", "y", "heading")
_T = operator.attrgetter("t")


def _poses_of(items: Iterable[object]) -> np.ndarray:
    """(x, y, heading) of model objects -> (n, 3); attrgetter + fromiter is the fastest."""
    return np.fromiter(itertools.chain.from_iterable(map(_POSE, items)), float).reshape(-1, 3)


def pack_agents(agents: list[Agent]) -> AgentTable:
    """The agents as arrays (reading the models is per agent by necessity; nothing after)."""
    n = len(agents)
    state = np.fromiter(itertools.chain.from_iterable(map(_STATE, agents)), float,
                        count=8 * n).reshape(n, 8)
    predicted = np.array([a.prediction is not None for a in agents], dtype=bool)
    by_stamps: dict[tuple[float, ...], list[int]] = {}
    for i in np.nonzero(predicted)[0].tolist():
        by_stamps.setdefault(tuple(map(_T, agents[i].prediction or ())), []).append(i)
    groups = []
    for stamps, members in by_stamps.items():
        knots = np.empty((len(members), 1 + len(stamps), 3))
        knots[:, 0] = state[members, :3]
        knots[:, 1:] = _poses_of(itertools.chain.from_iterable(
            agents[i].prediction or () for i in members)).reshape(len(members), len(stamps), 3)
        turn = np.diff(knots[..., 2], axis=1)  # unwrap: each turn taken the short way
        knots[:, 1:, 2] = knots[:, :1, 2] + np.cumsum((turn + np.pi) % (2 * np.pi) - np.pi,
                                                      axis=1)
        groups.append(PredictionGroup(np.array(members), np.array((0.0, *stamps)), knots))
    return AgentTable(state=state, predicted=predicted, groups=tuple(groups))


def reach_bounds(table: AgentTable, horizon: float) -> tuple[np.ndarray, np.ndarray]:
    """A bounding box (lo, hi: (n_agents, 2)) that holds each agent's box over [0, horizon].

    A kinematic agent going straight stays on the segment to where it ends; a turning one
    within the distance it travels of where it is; a predicted one within its knots' box,
    grown by the last segment's extrapolation past the last knot.
    """
    s = table.state
    reach = 0.5 * np.hypot(s[:, StateIdx.LENGTH], s[:, StateIdx.WIDTH])
    v0, a = s[:, StateIdx.SPEED], s[:, StateIdx.ACCEL]
    t_stop = np.divide(-v0, a, out=np.full_like(a, np.inf), where=a < -1e-6)
    t_eff = np.minimum(horizon, t_stop)
    arc = v0 * t_eff + 0.5 * a * t_eff**2  # [m] distance travelled by the end
    heading = s[:, StateIdx.HEADING]
    end = s[:, :2] + arc[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    lo = np.minimum(s[:, :2], end)  # straight paths: the segment's two ends bound it
    hi = np.maximum(s[:, :2], end)
    turning = s[:, StateIdx.YAW_RATE] != 0.0  # a turning path stays within `arc` of its start
    lo[turning] = s[turning, :2] - arc[turning, None]
    hi[turning] = s[turning, :2] + arc[turning, None]
    lo -= reach[:, None]
    hi += reach[:, None]
    for group in table.groups:
        xy = group.knots[..., :2]  # (k, m, 2)
        extra = max(0.0, horizon - float(group.knot_t[-1]))
        velocity = (xy[:, -1] - xy[:, -2]) / (group.knot_t[-1] - group.knot_t[-2])
        tip = xy[:, -1] + velocity * extra
        g_lo = np.minimum(xy.min(axis=1), tip)
        g_hi = np.maximum(xy.max(axis=1), tip)
        lo[group.members] = g_lo - reach[group.members, None]
        hi[group.members] = g_hi + reach[group.members, None]
    return lo, hi


def _kinematic(state: np.ndarray, times: np.ndarray) -> np.ndarray:
    """state (n, >= 6) by StateIdx -> poses (n, n_times, 3)."""
    x0, y0, h0, v0, a, w = (state[:, i, None] for i in range(6))
    braking = a < -1e-6  # [m/s^2] tinier decelerations never stop within a horizon
    t_stop = np.divide(-v0, a, out=np.full_like(a, np.inf), where=braking)  # (n, 1) [s]
    t_eff = np.minimum(times[None, :], t_stop)  # (n, n_times) time spent moving
    arc = v0 * t_eff + 0.5 * a * t_eff**2  # distance along the path since t = 0
    poses = np.empty((len(state), len(times), 3))
    if w.any():
        dist = np.diff(arc, axis=1)  # (n, n_times - 1)
        h_mid = h0 + w * 0.5 * (times[1:] + times[:-1])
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


def rollout_table(table: AgentTable, idcs: np.ndarray, times: np.ndarray) -> AgentRollout:
    """The poses of agents `idcs` (in that order) at each of `times` (s, from 0)."""
    poses = np.empty((len(idcs), len(times), 3))
    predicted = table.predicted[idcs]
    kinematic = ~predicted
    if kinematic.any():
        poses[kinematic] = _kinematic(table.state[idcs[kinematic]], times)
    if predicted.any():
        slot = np.full(len(table.state), -1)
        slot[idcs] = np.arange(len(idcs))
        for group in table.groups:
            wanted = slot[group.members] >= 0
            if wanted.any():
                poses[slot[group.members[wanted]]] = _interpolate(
                    group.knot_t, group.knots[wanted], times)
    state = table.state[idcs]
    return AgentRollout(poses=poses, length=state[:, StateIdx.LENGTH],
                        width=state[:, StateIdx.WIDTH])


def rollout_agents(agents: list[Agent], times: np.ndarray) -> AgentRollout:
    """Every agent's pose at each of `times` (s, starting at 0)."""
    return rollout_table(pack_agents(agents), np.arange(len(agents)), times)
