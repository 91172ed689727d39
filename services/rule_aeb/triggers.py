"""Algorithm 1's per-step quantities for every agent at once: collision C_t and TTC_t.

Definitions (steps t = 0, dt, ..., horizon of the ego's rollout along its plan):

- C_t (collision): the ego's footprint at t overlaps agent i's box at t (touching counts).
- TTC_t (time to collision at step t): the smallest d in {dt, 2 dt, ...}, d < the larger of
  `ttc_threshold` and `warning_ttc`, at which the ego, continuing from its step-t pose at its
  step-t speed and heading (constant velocity, as nuPlan and NAVSIM project it), overlaps
  agent i at t + d (the agent following its own rollout); infinite when there is none or the
  ego is stopped (speed < `stopped_speed`).

Contacts from behind (the agent's centre at a bearing beyond `rear_angle_deg` from the
ego's heading) are rear-end hits that braking cannot avoid, and are not counted (NAVSIM
does not count them at fault). With a drivable area D, TTC_t ignores agents whose boxes
stay wholly outside D over the whole rollout: a constant-velocity projection that leaves the
road on a curve must not brake for cars parked off it. C_t is never filtered by D: if the
plan itself drives into something, that is a collision wherever it is.

Every geometric test runs on batched arrays, in three stages: agents whose whole rollout
stays clear of the ego's swept bounding box are dropped; bounding circles filter the
(agent, step[, offset]) pairs; the exact separating-axis test decides the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from .agents import AgentRollout, AgentTable, reach_bounds
from .config import RuleConfig
from .ego import EgoRollout
from .geometry import PoseIdx, box_corners, boxes_overlap, circles_may_touch

__all__ = ["EgoSweep", "Triggers", "evaluate_triggers", "n_offsets", "nearby_agents",
           "sweep_ego"]

_REFINE_SAMPLES = 16  # contact time resolution within a step: dt / 16


@dataclass(frozen=True)
class Triggers:
    collision: np.ndarray  # (n_agents, n_steps + 1) bool, C_t per agent
    ttc: np.ndarray  # (n_agents, n_steps + 1) [s] TTC_t per agent, inf when none
    contact_time: np.ndarray  # (n_agents,) [s] first contact, refined within its step; inf
    off_area_steps: np.ndarray  # (n_steps + 1,) bool: ego footprint leaves the drivable area


def n_offsets(config: RuleConfig) -> int:
    """Number of projection offsets d = j dt (j >= 1) strictly below the larger TTC bound."""
    limit = max(config.ttc_threshold, config.warning_ttc)
    return max(0, math.ceil(limit / config.dt - 1e-9) - 1)


def _from_behind(ego_pose: np.ndarray, agent_xy: np.ndarray, rear_angle: float) -> np.ndarray:
    """True for agents whose centre now lies beyond `rear_angle` [rad] of the ego's heading."""
    d = agent_xy - ego_pose[:2]
    bearing = np.arctan2(d[:, 1], d[:, 0]) - ego_pose[PoseIdx.HEADING]
    bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
    return np.abs(bearing) > rear_angle


def _refine(ego: EgoRollout, agents: AgentRollout, agent_idcs: np.ndarray, step: int
            ) -> np.ndarray:
    """Contact times in (t_{step-1}, t_step]: the first of `_REFINE_SAMPLES` sub-steps whose
    linearly interpolated poses overlap, all tested in one batch."""
    frac = np.arange(1, _REFINE_SAMPLES + 1) / _REFINE_SAMPLES  # (r,)
    e0, e1 = ego.poses[step - 1], ego.poses[step]
    e_sub = e0 + frac[:, None] * (e1 - e0)  # (r, 3)
    a0, a1 = agents.poses[agent_idcs, step - 1], agents.poses[agent_idcs, step]  # (m, 3)
    a_sub = a0[:, None] + frac[None, :, None] * (a1 - a0)[:, None]  # (m, r, 3)
    hit = boxes_overlap(e_sub[None], ego.length, ego.width, a_sub,
                        agents.length[agent_idcs, None], agents.width[agent_idcs, None])
    hit[:, -1] = True  # the step itself overlaps
    return ego.times[step - 1] + frac[hit.argmax(axis=1)] * (ego.times[step] - ego.times[step - 1])


def _off_area(ego: EgoRollout, area: shapely.Geometry | None) -> np.ndarray:
    """Steps whose ego footprint is not covered by the drivable area."""
    if area is None:
        return np.zeros(len(ego.times), dtype=bool)
    reach = 0.5 * math.hypot(ego.length, ego.width)
    lo, hi = ego.poses[:, :2].min(axis=0) - reach, ego.poses[:, :2].max(axis=0) + reach
    if shapely.covered_by(shapely.box(lo[0], lo[1], hi[0], hi[1]), area):
        return np.zeros(len(ego.times), dtype=bool)  # the whole swept box is on the road
    corners = box_corners(ego.poses, ego.length, ego.width)  # (n_steps, 4, 2)
    return ~shapely.covered_by(shapely.polygons(corners), area)


def _offroad(agents: AgentRollout, idcs: np.ndarray, area: shapely.Geometry) -> np.ndarray:
    """True for agents (of `idcs`) whose boxes stay wholly outside `area` the whole time:
    the convex hull of all their boxes misses it. Only run for agents with a TTC hit."""
    corners = box_corners(agents.poses[idcs], agents.length[idcs, None],
                          agents.width[idcs, None])  # (k, n_times, 4, 2)
    hulls = shapely.convex_hull(shapely.multipoints(corners.reshape(len(idcs), -1, 2)))
    return ~shapely.intersects(hulls, area)


@dataclass(frozen=True)
class EgoSweep:
    """The ego at each step t projected at constant velocity by offsets d = j dt (j = 0:
    the step's own pose). Built once per assessment, shared by both phases."""

    poses: np.ndarray  # (n_steps, n_off + 1, 3)
    valid: np.ndarray  # (n_steps, n_off + 1) bool: offsets j >= 1 only while moving
    offsets: np.ndarray  # (n_off + 1,) [s]
    lo: np.ndarray  # (2,) bounding box of all valid projected centres
    hi: np.ndarray  # (2,)


def sweep_ego(ego: EgoRollout, config: RuleConfig) -> EgoSweep:
    n_off = n_offsets(config)
    offsets = config.dt * np.arange(n_off + 1)
    heading = ego.poses[:, PoseIdx.HEADING]
    step = ego.speeds[:, None] * offsets[None, :]  # (n_steps, n_off + 1) [m]
    poses = np.empty((len(heading), n_off + 1, 3))
    poses[..., 0] = ego.poses[:, 0, None] + step * np.cos(heading)[:, None]
    poses[..., 1] = ego.poses[:, 1, None] + step * np.sin(heading)[:, None]
    poses[..., 2] = heading[:, None]
    valid = np.empty((len(heading), n_off + 1), dtype=bool)
    valid[:, 0] = True
    valid[:, 1:] = (ego.speeds >= config.stopped_speed)[:, None]
    # projections are straight: the step poses and their farthest valid ends bound them
    last = np.where(valid[:, -1], n_off, 0)
    ends = poses[np.arange(len(heading)), last, :2]
    xy = np.concatenate([ego.poses[:, :2], ends])
    return EgoSweep(poses, valid, offsets, xy.min(axis=0), xy.max(axis=0))


def nearby_agents(ego: EgoRollout, sweep: EgoSweep, table: AgentTable,
                  config: RuleConfig) -> np.ndarray:
    """The broad phase: indices of the agents that can come near the ego at all.

    An agent counts when its conservative bounding box over the whole rollout (plus the
    projection offsets) meets the box swept by the ego and its constant-velocity
    projections, and it is not behind the ego now.
    """
    if len(table.state) == 0:
        return np.zeros(0, dtype=int)
    ego_radius = 0.5 * math.hypot(ego.length, ego.width)
    a_lo, a_hi = reach_bounds(table, float(ego.times[-1] + sweep.offsets[-1]))
    near = ((a_lo <= sweep.hi + ego_radius) & (a_hi >= sweep.lo - ego_radius)).all(axis=1)
    idcs = near.nonzero()[0]
    behind = _from_behind(ego.poses[0], table.state[idcs, :2],
                          math.radians(config.rear_angle_deg))
    return idcs[~behind]


def evaluate_triggers(ego: EgoRollout, sweep: EgoSweep, agents: AgentRollout,
                      config: RuleConfig, area: shapely.Geometry | None) -> Triggers:
    """C_t and TTC_t for the agents given (usually `nearby_agents`' rollouts); `agents`
    must cover times 0 .. (n_steps + n_offsets) dt."""
    n_agents = len(agents.poses)
    n_steps, n_off1 = sweep.valid.shape  # steps incl. t = 0; offsets incl. 0
    collision = np.zeros((n_agents, n_steps), dtype=bool)
    ttc = np.full((n_agents, n_steps), np.inf)
    contact_time = np.full(n_agents, np.inf)
    off_area = _off_area(ego, area)
    if n_agents == 0:
        return Triggers(collision, ttc, contact_time, off_area)
    proj, valid, offsets = sweep.poses, sweep.valid, sweep.offsets
    ego_radius = 0.5 * math.hypot(ego.length, ego.width)
    length, width = agents.length, agents.width
    radius = 0.5 * np.hypot(length, width)

    # pairs (agent, step t, offset d): projected ego vs the agent at t + d; d = 0 is C_t
    later = np.arange(n_steps)[:, None] + np.arange(n_off1)[None, :]  # (n_steps, n_off + 1)
    future = agents.poses[:, later]  # (n_agents, n_steps, n_off + 1, 3)
    cand = circles_may_touch(proj[None, ..., :2], ego_radius, future[..., :2],
                             radius[:, None, None]) & valid[None]
    ai, ki, ji = np.nonzero(cand)
    hit = boxes_overlap(proj[ki, ji], ego.length, ego.width, future[ai, ki, ji],
                        length[ai], width[ai])
    if not hit.any():
        return Triggers(collision, ttc, contact_time, off_area)
    at_once = ji == 0
    c_hit = hit & at_once
    collision[ai[c_hit], ki[c_hit]] = True
    t_hit = hit & ~at_once
    if area is not None and t_hit.any():
        # TTC_t ignores agents that never touch the drivable area
        offroad = np.zeros(n_agents, dtype=bool)
        hit_agents = np.unique(ai[t_hit])
        offroad[hit_agents] = _offroad(agents, hit_agents, area)
        t_hit &= ~offroad[ai]
    # the smallest offset per (agent, step); where C_t holds TTC_t is 0, and C_t covers it
    np.minimum.at(ttc, (ai[t_hit], ki[t_hit]), offsets[ji[t_hit]])
    ttc[collision] = np.inf

    hit_any = collision.any(axis=1)
    if hit_any.any():
        first = np.where(hit_any, collision.argmax(axis=1), n_steps)
        step = int(first.min())
        contact_time[hit_any] = ego.times[first[hit_any]]
        if step > 0:
            at_step = np.nonzero(first == step)[0]
            contact_time[at_step] = _refine(ego, agents, at_step, step)
    return Triggers(collision, ttc, contact_time, off_area)
