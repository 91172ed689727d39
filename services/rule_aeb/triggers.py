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

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import shapely

from .agents import AgentRollout, AgentTable, reach_bounds
from .arrays import as_complex, frozen, windows
from .config import RuleConfig
from .ego import EgoRollout
from .geometry import PoseIdx, bounds, box_corners, boxes_overlap, overlap_in_frame

__all__ = ["EgoSweep", "Triggers", "evaluate_triggers", "n_offsets", "nearby_agents",
           "sweep_ego"]

_REFINE_SAMPLES = 16  # contact time resolution within a step: dt / 16
TOUCH = 1e-8  # [m] slack of the pre-filters, above the separating-axis test's 1e-9 tolerance


class Triggers(NamedTuple):
    collision: np.ndarray  # (n_agents, n_steps + 1) bool, C_t per agent
    ttc: np.ndarray  # (n_agents, n_steps + 1) [s] TTC_t per agent, inf when none
    contact_time: np.ndarray  # (n_agents,) [s] first contact, refined within its step; inf
    off_area_steps: np.ndarray  # (n_steps + 1,) bool: ego footprint leaves the drivable area
    hit: bool  # False: no collision and no TTC_t anywhere (the arrays above say nothing)


def n_offsets(config: RuleConfig) -> int:
    """Number of projection offsets d = j dt (j >= 1) strictly below the larger TTC bound."""
    return _n_offsets(max(config.ttc_threshold, config.warning_ttc), config.dt)


@functools.lru_cache(maxsize=64)
def _n_offsets(limit: float, dt: float) -> int:
    return max(0, math.ceil(limit / dt - 1e-9) - 1)


def _from_behind(ego_pose: Sequence[float], agent_xy: np.ndarray, rear_angle: float
                 ) -> np.ndarray:
    """True for agents whose centre now lies beyond `rear_angle` [rad] of the ego's heading:
    their offset's component along the heading is below cos(rear_angle) times its length.

    An agent centred on the ego's centre (no offset, so no bearing) is never "behind": it
    is a contact now. With `rear_angle` = pi nothing is behind.
    """
    if rear_angle >= math.pi:
        return np.zeros(len(agent_xy), dtype=bool)
    heading = float(ego_pose[PoseIdx.HEADING])
    gap = as_complex(agent_xy) - complex(ego_pose[PoseIdx.X], ego_pose[PoseIdx.Y])
    along = (gap * complex(math.cos(heading), -math.sin(heading))).real
    return along < math.cos(rear_angle) * np.abs(gap)


def _refine(ego: EgoRollout, agents: AgentRollout, agent_idcs: np.ndarray, step: int
            ) -> np.ndarray:
    """Contact times in (t_{step-1}, t_step]: the first of `_REFINE_SAMPLES` sub-steps whose
    linearly interpolated poses overlap, all tested in one batch."""
    frac = np.arange(1, _REFINE_SAMPLES + 1) / _REFINE_SAMPLES  # (r,)
    e0, e1 = ego.poses[step - 1], ego.poses[step]
    e_sub = e0 + frac[:, None] * (e1 - e0)  # (r, 3)
    poses = agents.poses[agent_idcs]  # (m, n_times, 3)
    a0, a1 = poses[:, step - 1], poses[:, step]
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
    x_min, y_min, x_max, y_max = ego.box
    if shapely.covered_by(shapely.box(x_min - reach, y_min - reach, x_max + reach,
                                      y_max + reach), area):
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


class EgoSweep(NamedTuple):
    """The ego at each step t projected at constant velocity by offsets d = j dt (j = 0:
    the step's own pose), as distances along its heading. Built once per assessment, shared
    by both phases."""

    offsets: np.ndarray  # (n_off + 1,) [s]
    step_of: np.ndarray  # (n_steps * (n_off + 1),) the step k of a flat (k, j) index
    offset_of: np.ndarray  # (n_steps * (n_off + 1),) the offset index j of it
    frame: np.ndarray  # (n_steps, 1, 1) complex exp(-i heading): world -> step frame
    shift: np.ndarray  # (n_steps, n_off + 1, 1) complex: the projected centre, turned; real
    #                    +inf for offsets j >= 1 of a stopped step (no projection: nothing
    #                    is near it), so that the bounding circles drop those pairs
    half_size: complex  # [m] the ego's half length + i half width
    radius: float  # [m] the ego's bounding circle
    box: tuple[float, float, float, float]  # centre x, y and half sizes of the box that
    #                                         holds every valid projected centre
    span: float  # [s] the last time the agents' grid covers: horizon + the longest offset


@functools.lru_cache(maxsize=64)
def _offset_grid(n_steps: int, n_off1: int, dt: float) -> tuple[np.ndarray, ...]:
    """offsets (n_off1,) [s], and the step k and the offset j of each flat index of the
    (n_steps, n_off1) grid; read-only, shared by every assessment with this grid."""
    offsets = dt * np.arange(n_off1)
    return frozen(offsets, *np.divmod(np.arange(n_steps * n_off1), n_off1))


def sweep_ego(ego: EgoRollout, config: RuleConfig) -> EgoSweep:
    """The constant-velocity projections of every step, and the box that holds them."""
    n_off1 = n_offsets(config) + 1
    offsets, step_of, offset_of = _offset_grid(len(ego.times), n_off1, config.dt)
    advance = np.multiply.outer(ego.speeds, offsets)  # (n_steps, n_off + 1) [m]
    # projections are straight: the step poses and their farthest valid ends bound them, in
    # Python floats (a few points); reach is offsets[-1], computed as _offset_grid does
    reach, stopped_speed = config.dt * (n_off1 - 1), config.stopped_speed
    stopped = [k for k, row in enumerate(ego.rows) if row[5] < stopped_speed]
    ends = [(x + (speed * reach) * cos, y + (speed * reach) * sin)
            for x, y, _, cos, sin, speed in ego.rows if speed >= stopped_speed]
    x_min, y_min, x_max, y_max = bounds(ends, ego.box)
    if stopped:  # j = 0 (C_t) is tested even when stopped
        advance[stopped, 1:] = np.inf
    # rows of the ego's table hold x, y and cos, sin side by side: complex views of them;
    # a world point w is at w * frame - shift in the frame of step k projected by offset j
    xy = as_complex(ego.poses[:, :2])
    direction = as_complex(ego.direction)
    frame = direction.conj()[:, None]  # (n_steps, 1)
    shift = (xy * frame[:, 0])[:, None] + advance
    return EgoSweep(offsets, step_of, offset_of, frame[:, :, None], shift[:, :, None],
                    complex(0.5 * ego.length, 0.5 * ego.width),
                    0.5 * math.hypot(ego.length, ego.width),
                    (0.5 * (x_min + x_max), 0.5 * (y_min + y_max), 0.5 * (x_max - x_min),
                     0.5 * (y_max - y_min)), (len(ego.times) - 1) * config.dt + reach)


def nearby_agents(ego: EgoRollout, sweep: EgoSweep, table: AgentTable,
                  config: RuleConfig) -> np.ndarray:
    """The broad phase: indices of the agents that can come near the ego at all.

    An agent counts when its conservative bounding box over the whole rollout (plus the
    projection offsets) meets the box swept by the ego and its constant-velocity
    projections, and it is not behind the ego now.
    """
    if len(table.state) == 0:
        return np.zeros(0, dtype=int)
    margin = sweep.radius + TOUCH  # touching counts: keep exact contacts out of rounding
    box = reach_bounds(table, sweep.span)
    x, y, half_x, half_y = sweep.box
    near = np.abs(box.x - x) <= box.half_x + (half_x + margin)
    near &= np.abs(box.y - y) <= box.half_y + (half_y + margin)
    near &= ~_from_behind(ego.rows[0], table.state[:, :2], math.radians(config.rear_angle_deg))
    return near.nonzero()[0]


@functools.lru_cache(maxsize=128)
def _no_hits(n_agents: int, n_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read-only collision, TTC_t and contact arrays of a scene where nothing is hit."""
    return frozen(np.zeros((n_agents, n_steps), dtype=bool),
                  np.full((n_agents, n_steps), np.inf), np.full(n_agents, np.inf))


def evaluate_triggers(ego: EgoRollout, sweep: EgoSweep, agents: AgentRollout,
                      config: RuleConfig, area: shapely.Geometry | None) -> Triggers:
    """C_t and TTC_t for the agents given (usually `nearby_agents`' rollouts); `agents`
    must cover times 0 .. (n_steps + n_offsets) dt.

    The pairs (agent, step t, offset d) compare the ego projected from step t by d with
    the agent at t + d (d = 0 is C_t), in the frame of the ego at step t, where the
    projection is a shift along x: the agents' positions are turned into each step's frame
    once (as complex numbers: one product), bounding circles pick the candidate pairs, and
    `geometry.overlap_in_frame`, the separating-axis test in that frame, decides them.
    """
    n_agents = len(agents.sizes)
    n_steps = len(ego.times)
    off_area = _off_area(ego, area)
    if n_agents == 0:
        return Triggers(*_no_hits(n_agents, n_steps), off_area, hit=False)
    # the agent's centre in the projected ego's frame, (n_steps, n_off1, n_agents): at
    # offset j of step k, the agent at time k + j
    rel = windows(agents.where, len(sweep.offsets)) * sweep.frame - sweep.shift
    half_sizes = 0.5 * as_complex(agents.sizes)  # (n_agents,) half length + i half width
    # bounding circles, grown by the contact tolerance so that boxes touching exactly are
    # decided by the separating-axis test (which counts them), not by rounding here
    reach = np.abs(half_sizes) + (sweep.radius + TOUCH)
    pairs = (np.abs(rel) <= reach).ravel().nonzero()[0]
    if len(pairs) == 0:
        return Triggers(*_no_hits(n_agents, n_steps), off_area, hit=False)
    kj, ai = np.divmod(pairs, n_agents)
    ki, ji = sweep.step_of[kj], sweep.offset_of[kj]
    turn = agents.heading[ki + ji, ai] - ego.poses[ki, 2]  # the agent's heading, that frame
    hit = overlap_in_frame(rel.ravel()[pairs], np.exp(1j * turn), sweep.half_size,
                           half_sizes[ai])
    if not np.count_nonzero(hit):
        return Triggers(*_no_hits(n_agents, n_steps), off_area, hit=False)
    collision = np.zeros((n_agents, n_steps), dtype=bool)
    ttc = np.full((n_agents, n_steps), np.inf)
    contact_time = np.full(n_agents, np.inf)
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
    np.minimum.at(ttc, (ai[t_hit], ki[t_hit]), sweep.offsets[ji[t_hit]])
    ttc[collision] = np.inf

    hit_any = collision.any(axis=1)
    if hit_any.any():
        first = np.where(hit_any, collision.argmax(axis=1), n_steps)
        step = int(first.min())
        contact_time[hit_any] = ego.times[first[hit_any]]
        if step > 0:
            at_step = np.nonzero(first == step)[0]
            contact_time[at_step] = _refine(ego, agents, at_step, step)
    return Triggers(collision, ttc, contact_time, off_area, hit=True)
