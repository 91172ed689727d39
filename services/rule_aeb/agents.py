"""Other agents' future boxes on the rollout's time grid, for all agents at once.

An agent with a `prediction` follows it, interpolated linearly in time from its current
pose (t = 0) through the predicted poses, each turn taken the short way; past the last
predicted pose it goes on at the last segment's velocity with the last heading. An agent
without one moves by a kinematic model from its state: constant acceleration along its
heading (speed clamped at 0) and constant yaw rate, integrated at each step's midpoint.

The agents become arrays once (`pack_agents`, from `proto.scene.agent_numbers`' buffers);
`reach_bounds` gives every agent a conservative bounding box over the whole rollout without
rolling it out, so that only the agents that can come near the ego are rolled out at all
(the broad phase).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from proto import Agent
from proto.scene import AGENT_STATE, AgentNumbers, agent_numbers

from .arrays import as_complex, frozen

__all__ = ["AgentRollout", "AgentTable", "ReachBox", "pack_agents", "reach_bounds",
           "rollout_agents", "rollout_table"]


class StateIdx:
    """Columns of the agents' state rows, in `proto.scene.AGENT_STATE` order (plain ints:
    indexing with an IntEnum member costs a thousand instructions more, ten times a call)."""

    X = AGENT_STATE.index("x")
    Y = AGENT_STATE.index("y")
    HEADING = AGENT_STATE.index("heading")
    SPEED = AGENT_STATE.index("speed")
    ACCEL = AGENT_STATE.index("acceleration")
    YAW_RATE = AGENT_STATE.index("yaw_rate")
    LENGTH = AGENT_STATE.index("length")
    WIDTH = AGENT_STATE.index("width")


class PredictionGroup(NamedTuple):
    """Agents whose predictions share time stamps (a motion head gives all the same)."""

    members: np.ndarray  # (k,) agent indices
    stamps: np.ndarray  # (m,) [s] the predicted poses' times
    key: bytes  # the stamps' bytes, the interpolation weights' cache key
    knots: np.ndarray  # (m + 1, k, 3) x, y, heading at t = 0 then at the stamps, knot-major
    #                    (as reductions over knots want); headings as given, not unwrapped


class AgentTable(NamedTuple):
    state: np.ndarray  # (n_agents, 8) indexed by StateIdx
    groups: tuple[PredictionGroup, ...]  # the predicted agents, members in ascending order


class AgentRollout(NamedTuple):
    """Centres and headings on a time grid, time-major, the centres as complex numbers
    x + iy: every later step gathers over time, and turns positions into another frame,
    which for complex numbers is one product."""

    where: np.ndarray  # (n_times, n_agents) complex box centre x + iy
    heading: np.ndarray  # (n_times, n_agents) [rad]
    sizes: np.ndarray  # (n_agents, 2) [m] length, width

    @property
    def length(self) -> np.ndarray:
        return self.sizes[:, 0]

    @property
    def width(self) -> np.ndarray:
        return self.sizes[:, 1]

    @property
    def poses(self) -> np.ndarray:
        """(n_agents, n_times, 3) x, y, heading, agent-major (a new array)."""
        return np.stack((self.where.real.T, self.where.imag.T, self.heading.T), axis=-1)


def pack_agents(agents: list[Agent]) -> AgentTable:
    """The agents as arrays, from their numbers (`proto.scene.agent_numbers`: read from the
    models once per validated scene); nothing here reads a model."""
    n = len(agents)
    numbers = agent_numbers(agents)
    state = np.frombuffer(numbers.state).reshape(n, len(AGENT_STATE))
    if not numbers.predicted:
        return AgentTable(state, ())
    return AgentTable(state, _prediction_groups(state, numbers))


def _prediction_groups(state: np.ndarray, numbers: AgentNumbers
                       ) -> tuple[PredictionGroup, ...]:
    """The predicted agents grouped by their time stamps."""
    flat = np.frombuffer(numbers.poses).reshape(-1, 4)  # (total, 4) t, x, y, heading
    members, counts = numbers.predicted, numbers.counts
    if counts.count(counts[0]) == len(counts):
        rows = flat.reshape(len(members), counts[0], 4)
        stamps = rows[0, :, 0]
        key = stamps.tobytes()
        # the common case: shared time stamps (compared as bytes: a third of the numpy way)
        if flat[:, 0].tobytes() == key * len(members):
            return (_group(state, np.fromiter(members, np.intp, len(members)), stamps, rows,
                           key),)
    by_stamps: dict[bytes, list[int]] = {}
    starts = np.cumsum([0, *counts]).tolist()
    for k in range(len(members)):  # only for predictions with different time stamps
        by_stamps.setdefault(flat[starts[k]:starts[k + 1], 0].tobytes(), []).append(k)
    return tuple(_group(state, np.array([members[k] for k in ks]), np.frombuffer(key),
                        np.stack([flat[starts[k]:starts[k + 1]] for k in ks]), key)
                 for key, ks in by_stamps.items())


def _group(state: np.ndarray, members: np.ndarray, stamps: np.ndarray, poses: np.ndarray,
           key: bytes) -> PredictionGroup:
    """A group from its members' poses (k, m, 4) t, x, y, heading."""
    knots = np.empty((1 + len(stamps), len(members), 3))  # C order, as the reductions want
    knots[0] = state.take(members, axis=0)[:, :3]  # take: a third of state[members, :3]
    knots[1:] = poses[:, :, 1:].transpose(1, 0, 2)
    return PredictionGroup(members, stamps, key, knots)


class ReachBox(NamedTuple):
    """Per agent, a box x +- half_x, y +- half_y (each (n_agents,)) that holds its box over
    the whole rollout: centre and half sizes, as the broad phase compares them."""

    x: np.ndarray
    y: np.ndarray
    half_x: np.ndarray
    half_y: np.ndarray


def reach_bounds(table: AgentTable, horizon: float) -> ReachBox:
    """A box that holds each agent's box over [0, horizon].

    A kinematic agent going straight stays on the segment along its heading as long as the
    distance it could travel without braking; a turning one within that distance of where
    it is; a predicted one within its knots' box, grown by the last segment's extrapolation
    past the last knot. Written as one-dimensional operations on columns: on this machine a
    broadcast two-dimensional numpy operation costs three or four one-dimensional ones.
    """
    s = table.state
    half_t = 0.5 * horizon
    # [m] half a bound on the distance travelled: braking is ignored (looser for braking
    # agents, and half the array operations of stopping them exactly)
    half_arc = half_t * (s[:, StateIdx.SPEED] + half_t * np.maximum(s[:, StateIdx.ACCEL], 0.0))
    heading = s[:, StateIdx.HEADING]
    dx = half_arc * np.cos(heading)  # straight paths: a segment, centred half-way along
    dy = half_arc * np.sin(heading)
    radius = 0.5 * np.hypot(s[:, StateIdx.LENGTH], s[:, StateIdx.WIDTH])
    box = ReachBox(s[:, StateIdx.X] + dx, s[:, StateIdx.Y] + dy, np.abs(dx) + radius,
                   np.abs(dy) + radius)
    turning = (s[:, StateIdx.YAW_RATE] != 0.0).nonzero()[0]
    if len(turning):  # a turning path stays within its length of its start
        box.x[turning] = s[turning, StateIdx.X]
        box.y[turning] = s[turning, StateIdx.Y]
        box.half_x[turning] = box.half_y[turning] = 2.0 * half_arc[turning] + radius[turning]
    for group in table.groups:  # their knots' box, and the extrapolation past the last
        knots = group.knots  # (m + 1, k, 3); reduced whole: contiguous, that is cheaper
        t_last = float(group.stamps[-1])
        t_prev = float(group.stamps[-2]) if len(group.stamps) > 1 else 0.0
        last = knots[-1]
        tip = last + (last - knots[-2]) * (max(0.0, horizon - t_last) / (t_last - t_prev))
        lo = np.minimum(knots.min(axis=0), tip)  # (k, 3)
        hi = np.maximum(knots.max(axis=0), tip)
        mid, half = (lo + hi) * 0.5, (hi - lo) * 0.5
        members = group.members
        grown = radius[members]
        box.x.put(members, mid[:, 0])  # put: a fifth cheaper than box.x[members] = ...
        box.y.put(members, mid[:, 1])
        box.half_x.put(members, half[:, 0] + grown)
        box.half_y.put(members, half[:, 1] + grown)
    return box


_BRAKING = -1e-6  # [m/s^2] accelerations below this stop the agent; tinier ones never stop
#                   within a horizon


def _stop_time(v0: np.ndarray, a: np.ndarray) -> np.ndarray:
    """[s] when a braking agent stops (inf for the others)."""
    t_stop = np.empty_like(a)
    t_stop.fill(np.inf)
    return np.divide(-v0, a, out=t_stop, where=a < _BRAKING)


def _kinematic(state: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """state (n, >= 6) by StateIdx -> centres x + iy and headings, each (n_times, n)."""
    start = as_complex(state[:, :2])
    h0, v0, a, w = state[:, 2], state[:, 3], state[:, 4], state[:, 5]
    if not (np.count_nonzero(w) or np.count_nonzero(a < _BRAKING)):
        # none turns or stops: quadratic paths, one product with a cached basis in time
        u = np.exp(1j * h0)
        coefficients = np.empty((3, len(state)), dtype=np.complex128)
        coefficients[0] = start
        np.multiply(v0, u, out=coefficients[1])
        np.multiply(a, u, out=coefficients[2])
        return (_quadratic_basis(times.tobytes()) @ coefficients,
                np.repeat(h0[None], len(times), axis=0))
    t = times[:, None]
    t_eff = np.minimum(t, _stop_time(v0, a))  # (n_times, n) time spent moving
    arc = v0 * t_eff + 0.5 * a * t_eff**2  # distance along the path since t = 0
    if np.count_nonzero(w):
        h_mid = h0 + w * 0.5 * (times[1:] + times[:-1])[:, None]
        where = np.empty((len(times), len(state)), dtype=np.complex128)
        where[0] = start
        where[1:] = start + np.cumsum((arc[1:] - arc[:-1]) * np.exp(1j * h_mid), axis=0)
    else:  # straight lines: the travelled arc along a fixed heading
        where = start + arc * np.exp(1j * h0)
    return where, h0 + w * t


@functools.lru_cache(maxsize=64)
def _quadratic_basis(times: bytes) -> np.ndarray:
    """(n_times, 3) complex 1, t, t^2 / 2: start + v0 t u + a t^2 / 2 u as one product."""
    t = np.frombuffer(times)
    return frozen(np.stack((np.ones_like(t), t, 0.5 * t * t), axis=-1).astype(np.complex128))[0]


def _interpolate(group: PredictionGroup, rows: np.ndarray, times: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Agents `rows` of a group -> centres x + iy and headings, each (n_times, len(rows)):
    their knots, headings unwrapped, weighed onto the grid by `_weights` in one product."""
    knots = group.knots[:, rows]  # (m + 1, len(rows), 3), a copy
    heading = knots[:, :, 2]
    turn = heading[1:] - heading[:-1]
    if np.abs(turn).max() > np.pi:  # unwrap: each turn the short way
        heading[1:] = heading[0] + np.cumsum((turn + np.pi) % (2 * np.pi) - np.pi, axis=0)
    weighed = _weights(group.key, times.tobytes()) @ knots.reshape(len(knots), -1)
    by_position, by_heading = weighed.reshape(2, len(times), len(rows), 3)
    return as_complex(by_position[:, :, :2]), by_heading[:, :, 2]


@functools.lru_cache(maxsize=64)
def _weights(stamps: bytes, times: bytes) -> np.ndarray:
    """Linear interpolation from knots at t = 0 and `stamps` to `times`, as matrices
    (2, n_times, n_knots): for positions, extrapolating past the last knot along the last
    segment, and for headings, holding the last. Cached: a motion head's stamps and the
    rollout's grid recur request after request."""
    knot_t = np.concatenate(((0.0,), np.frombuffer(stamps)))
    grid = np.frombuffer(times)
    seg = np.searchsorted(knot_t[1:-1], grid, side="right")  # (n_times,) in [0, m - 1]
    w = (grid - knot_t[seg]) / (knot_t[seg + 1] - knot_t[seg])
    rows = np.arange(len(grid))
    weights = np.zeros((2, len(grid), len(knot_t)))
    for kind, w_kind in enumerate((w, np.minimum(w, 1.0))):
        weights[kind, rows, seg] = 1.0 - w_kind
        weights[kind, rows, seg + 1] = w_kind
    return frozen(weights)[0]


def rollout_table(table: AgentTable, idcs: np.ndarray, times: np.ndarray) -> AgentRollout:
    """The poses of agents `idcs` (in that order) at each of `times` (s, from 0).

    Every agent is rolled out kinematically (one batch, cheaper than selecting who needs
    it), then the predicted ones are overwritten by their predictions, group by group.
    """
    if len(idcs) == 0:
        return _no_agents(len(times))
    state = table.state[idcs]
    where, heading = _kinematic(state, times)
    for group in table.groups:  # members ascend: a search finds which agents are in it
        rows = group.members.searchsorted(idcs)
        slots = (group.members.take(rows, mode="clip") == idcs).nonzero()[0]
        if len(slots):
            where[:, slots], heading[:, slots] = _interpolate(group, rows[slots], times)
    return AgentRollout(where, heading, state[:, StateIdx.LENGTH:StateIdx.WIDTH + 1])


@functools.lru_cache(maxsize=64)
def _no_agents(n_times: int) -> AgentRollout:
    """The rollout of no agents (read-only): nothing near the ego is the common case."""
    return AgentRollout(*frozen(np.zeros((n_times, 0), dtype=np.complex128),
                                np.zeros((n_times, 0)), np.zeros((0, 2))))


def rollout_agents(agents: list[Agent], times: np.ndarray) -> AgentRollout:
    """Every agent's pose at each of `times` (s, starting at 0)."""
    return rollout_table(pack_agents(agents), np.arange(len(agents)), times)
