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

Every geometric test runs on batched arrays, in three stages: in a crowded scene, agents
whose whole rollout stays clear of the ego's swept bounding box are dropped; bounding
circles filter the (agent, step[, offset]) pairs; the exact separating-axis test decides the
rest.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import shapely

from .agents import AgentRollout, AgentTable, StateIdx, reach_bounds
from .arrays import as_complex, frozen, windows
from .config import RuleConfig
from .ego import EgoRollout
from .geometry import ConvexEdges, PoseIdx, bounds, box_corners, inside_convex, overlap_in_frame

__all__ = ["EgoSweep", "Triggers", "evaluate_triggers", "n_offsets", "nearby_agents",
           "sweep_ego"]

_REFINE_SAMPLES = 16  # contact time resolution within a step: dt / 16
_REFINE_FRACTIONS = frozen(np.arange(1, _REFINE_SAMPLES + 1) / _REFINE_SAMPLES)[0]
BROAD_PHASE_MIN_AGENTS = 64  # fewer agents than this skip the reach boxes: they cost more than
#                              rolling out and testing the agents they would drop (docs/rule.md)
AREA_MARGIN = 1e-6  # [m] the quick convex-area test's margin, far above its rounding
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


def _refine(ego: EgoRollout, agents: AgentRollout, agent_idcs: np.ndarray, step: int,
            ego_half: complex, agent_halves: np.ndarray) -> np.ndarray:
    """Contact times in (t_{step-1}, t_step]: the first of `_REFINE_SAMPLES` sub-steps whose
    linearly interpolated poses overlap, all tested in one batch in the frames of the ego's
    sub-step poses (`overlap_in_frame`, as `boxes_overlap` would from the world poses).
    `ego_half`, `agent_halves`: half length + i half width of the ego and of the agents
    `agent_idcs`."""
    frac = _REFINE_FRACTIONS  # (r,)
    e0, e1 = ego.poses[step - 1], ego.poses[step]
    e_x, e_y, e_h = (e0[:, None] + frac * (e1 - e0)[:, None])  # (3, r) by PoseIdx
    where = agents.where[step - 1:step + 1, agent_idcs]  # (2, m) complex: the steps' ends
    heading = agents.heading[step - 1:step + 1, agent_idcs]  # (2, m)
    # each agent's sub-step poses, (m, r): the pose at step - 1, plus frac of the step
    a_x = where.real[0, :, None] + frac * (where.real[1] - where.real[0])[:, None]
    a_y = where.imag[0, :, None] + frac * (where.imag[1] - where.imag[0])[:, None]
    a_h = heading[0, :, None] + frac * (heading[1] - heading[0])[:, None]
    gap = np.empty(a_x.shape, dtype=np.complex128)
    gap.real, gap.imag = a_x - e_x, a_y - e_y
    overlap_mask = overlap_in_frame(
        (gap * np.exp(-1j * e_h)).ravel(), np.exp(1j * (a_h - e_h)).ravel(),
        ego_half, np.repeat(agent_halves, len(frac))
    ).reshape(a_x.shape)
    overlap_mask[:, -1] = True  # the step itself overlaps
    first_sub = overlap_mask.argmax(axis=1)  # (m,)
    return ego.times[step - 1] + frac[first_sub] * (ego.times[step] - ego.times[step - 1])


def _off_area(ego: EgoRollout, area: shapely.Geometry | None,
              area_edges: ConvexEdges | None) -> np.ndarray:
    """Steps whose ego footprint is not covered by the drivable area (`area_edges`: the
    area's edges when it is one convex ring, else None)."""
    if area is None:
        return np.zeros(len(ego.times), dtype=bool)
    reach = 0.5 * math.hypot(ego.length, ego.width)
    x_min, y_min, x_max, y_max = ego.box
    x_min, y_min, x_max, y_max = x_min - reach, y_min - reach, x_max + reach, y_max + reach
    if area_edges is not None and inside_convex(
            area_edges, ((x_min, y_min), (x_max, y_min), (x_max, y_max), (x_min, y_max)),
            AREA_MARGIN):
        return np.zeros(len(ego.times), dtype=bool)  # the swept box is well inside the road
    if shapely.covered_by(shapely.box(x_min, y_min, x_max, y_max), area):
        return np.zeros(len(ego.times), dtype=bool)  # the whole swept box is on the road
    corners = box_corners(ego.poses, ego.length, ego.width)  # (n_steps, 4, 2)
    return ~shapely.covered_by(shapely.polygons(corners), area)


def _offroad(agents: AgentRollout, idcs: np.ndarray, area: shapely.Geometry,
             area_edges: ConvexEdges | None) -> np.ndarray:
    """True for agents (of `idcs`) whose boxes stay wholly outside `area` the whole time:
    the convex hull of all their boxes misses it. An agent whose centre lies inside the area
    now is not (its box meets the area), and needs no hull. Only run for agents with a TTC
    hit."""
    offroad_mask = np.zeros(len(idcs), dtype=bool)
    centre = agents.where[0, idcs]  # (k,) complex, at time 0
    if area_edges is not None and inside_convex(
            area_edges, ((z.real, z.imag) for z in centre.tolist()), AREA_MARGIN):
        return offroad_mask  # every centre well inside the road
    outside_mask = ~shapely.contains_xy(area, centre.real, centre.imag)
    if outside_mask.any():
        rest = idcs[outside_mask]
        corners = box_corners(agents.poses[rest], agents.length[rest, None],
                              agents.width[rest, None])  # (k', n_times, 4, 2)
        hulls = shapely.convex_hull(shapely.multipoints(corners.reshape(len(rest), -1, 2)))
        offroad_mask[outside_mask] = ~shapely.intersects(hulls, area)
    return offroad_mask


class EgoSweep(NamedTuple):
    """The ego at each step t projected at constant velocity by offsets d = j dt (j = 0:
    the step's own pose), as shifts along its heading in the step's frame. Built once per
    assessment, shared by both phases; n_proj = n_offsets + 1 offsets per step."""

    offsets: np.ndarray  # (n_proj,) [s] d = 0, dt, ..., n_offsets dt
    flat_step_idcs: np.ndarray  # (n_steps * n_proj,) the step k of a flat (k, j) index
    flat_offset_idcs: np.ndarray  # (n_steps * n_proj,) the offset j of a flat (k, j) index
    frame: np.ndarray  # (n_steps, 1, 1) complex exp(-i heading): world -> step frame
    shift: np.ndarray  # (n_steps, n_proj, 1) complex: the projected centre, in that frame
    stopped_steps: list[int]  # steps with the ego stopped: not projected, only C_t tested
    half_size: complex  # [m] the ego's half length + i half width
    radius: float  # [m] the ego's bounding circle
    box: tuple[float, float, float, float]  # [m] centre x, y and half sizes of the box that
    #                                         holds every projected centre
    span: float  # [s] the last time the agents' grid covers: horizon + the longest offset


@functools.lru_cache(maxsize=64)
def _projection_grid(n_steps: int, n_proj: int, dt: float) -> tuple[np.ndarray, ...]:
    """offsets (n_proj,) [s], and the step k and the offset j of each flat index of the
    (n_steps, n_proj) grid; read-only, shared by every assessment with this grid."""
    offsets = dt * np.arange(n_proj)
    return frozen(offsets, *np.divmod(np.arange(n_steps * n_proj), n_proj))


def sweep_ego(ego: EgoRollout, config: RuleConfig) -> EgoSweep:
    """The constant-velocity projections of every step, and the box that holds them."""
    offsets, flat_step_idcs, flat_offset_idcs = _projection_grid(
        len(ego.times), n_offsets(config) + 1, config.dt)
    longest = float(offsets[-1])  # [s]
    advance = np.multiply.outer(ego.speeds, offsets)  # (n_steps, n_proj) [m]
    # projections are straight: the step poses and each moving step's farthest projected
    # centre bound them, in Python floats (a few points)
    stopped_speed = config.stopped_speed
    stopped_steps: list[int] = []
    ends: list[tuple[float, float]] = []
    for k, (x, y, _, cos, sin, speed) in enumerate(ego.rows):
        if speed < stopped_speed:
            stopped_steps.append(k)
        else:
            ends.append((x + (speed * longest) * cos, y + (speed * longest) * sin))
    x_min, y_min, x_max, y_max = bounds(ends, ego.box)
    # the rows of the ego's table hold x, y and cos, sin side by side: complex views of
    # them; a world point w is at w * frame - shift in the frame of step k projected by j
    xy = as_complex(ego.poses[:, PoseIdx.POSITION])  # (n_steps,)
    frame = as_complex(ego.direction).conj()  # (n_steps,)
    shift = (xy * frame)[:, None] + advance  # (n_steps, n_proj)
    return EgoSweep(offsets, flat_step_idcs, flat_offset_idcs, frame[:, None, None],
                    shift[:, :, None], stopped_steps,
                    complex(0.5 * ego.length, 0.5 * ego.width),
                    0.5 * math.hypot(ego.length, ego.width),
                    (0.5 * (x_min + x_max), 0.5 * (y_min + y_max), 0.5 * (x_max - x_min),
                     0.5 * (y_max - y_min)), (len(ego.times) - 1) * config.dt + longest)


def nearby_agents(ego: EgoRollout, sweep: EgoSweep, table: AgentTable,
                  config: RuleConfig) -> np.ndarray:
    """The broad phase: indices of the agents that can come near the ego at all.

    An agent counts when it is not behind the ego now and, in a scene of at least
    `BROAD_PHASE_MIN_AGENTS` agents, its conservative bounding box over the whole rollout
    (plus the projection offsets) meets the box swept by the ego and its constant-velocity
    projections. The box test is exact to skip: it drops only agents that no pair of the
    narrow phase would find close.
    """
    if len(table.state) == 0:
        return np.zeros(0, dtype=int)
    near_mask = ~_from_behind(ego.rows[0], table.state[:, StateIdx.POSITION],
                              math.radians(config.rear_angle_deg))
    if len(table.state) >= BROAD_PHASE_MIN_AGENTS:
        margin = sweep.radius + TOUCH  # touching counts: keep exact contacts out of rounding
        box = reach_bounds(table, sweep.span)
        x, y, half_x, half_y = sweep.box
        near_mask &= np.abs(box.x - x) <= box.half_x + (half_x + margin)
        near_mask &= np.abs(box.y - y) <= box.half_y + (half_y + margin)
    return near_mask.nonzero()[0]


@functools.lru_cache(maxsize=128)
def _no_hits(n_agents: int, n_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read-only collision, TTC_t and contact arrays of a scene where nothing is hit."""
    collision, ttc, contact = frozen(np.zeros((n_agents, n_steps), dtype=bool),
                                     np.full((n_agents, n_steps), np.inf),
                                     np.full(n_agents, np.inf))
    return collision, ttc, contact


def evaluate_triggers(ego: EgoRollout, sweep: EgoSweep, agents: AgentRollout,
                      config: RuleConfig, area: shapely.Geometry | None,
                      area_edges: ConvexEdges | None = None) -> Triggers:
    """C_t and TTC_t for the agents given (usually `nearby_agents`' rollouts); `agents`
    must cover times 0 .. (n_steps + n_offsets) dt. `area_edges`: the drivable area's edges
    when it is one convex ring (`geometry.convex_edges`), for a quicker test of the ego's
    sweep against it.

    The pairs (agent, step t, offset d) compare the ego projected from step t by d with
    the agent at t + d (d = 0 is C_t), in the frame of the ego at step t, where the
    projection is a shift along x: the agents' positions are turned into each step's frame
    once (as complex numbers: one product), bounding circles pick the candidate pairs, and
    `geometry.overlap_in_frame`, the separating-axis test in that frame, decides them.
    """
    n_agents = len(agents.sizes)
    n_steps = len(ego.times)
    off_area = _off_area(ego, area, area_edges)
    if n_agents == 0:
        return Triggers(*_no_hits(n_agents, n_steps), off_area, hit=False)
    # each agent's centre in the frame of the ego projected from step k by offset j, at
    # time k + j: (n_steps, n_proj, n_agents)
    rel = windows(agents.where, len(sweep.offsets)) * sweep.frame - sweep.shift
    half_sizes = 0.5 * as_complex(agents.sizes)  # (n_agents,) half length + i half width
    # bounding circles, grown by the contact tolerance so that boxes touching exactly are
    # decided by the separating-axis test (which counts them), not by rounding here
    reach = np.abs(half_sizes) + (sweep.radius + TOUCH)
    close_mask = np.abs(rel) <= reach
    if sweep.stopped_steps:
        close_mask[sweep.stopped_steps, 1:] = False  # a stopped ego is not projected
    pair_idcs = close_mask.ravel().nonzero()[0]  # flat (step, offset, agent) indices
    if len(pair_idcs) == 0:
        return Triggers(*_no_hits(n_agents, n_steps), off_area, hit=False)
    flat_idcs, agent_idcs = np.divmod(pair_idcs, n_agents)
    step_idcs = sweep.flat_step_idcs[flat_idcs]
    offset_idcs = sweep.flat_offset_idcs[flat_idcs]
    # the agent's heading in the frame of the ego at its step
    turn = (agents.heading[step_idcs + offset_idcs, agent_idcs]
            - ego.poses[step_idcs, PoseIdx.HEADING])
    hit_mask = overlap_in_frame(rel.ravel()[pair_idcs], np.exp(1j * turn), sweep.half_size,
                                half_sizes[agent_idcs])
    if not np.count_nonzero(hit_mask):
        return Triggers(*_no_hits(n_agents, n_steps), off_area, hit=False)
    collision = np.zeros((n_agents, n_steps), dtype=bool)
    ttc = np.full((n_agents, n_steps), np.inf)
    contact_time = np.full(n_agents, np.inf)
    now_mask = offset_idcs == 0  # the step's own pose: C_t
    collision_mask = hit_mask & now_mask
    collision[agent_idcs[collision_mask], step_idcs[collision_mask]] = True
    ttc_mask = hit_mask & ~now_mask
    if area is not None and ttc_mask.any():
        # TTC_t ignores agents that never touch the drivable area
        offroad_mask = np.zeros(n_agents, dtype=bool)
        offroad_mask[agent_idcs[ttc_mask]] = True  # marks the agents with a TTC hit,
        ttc_agent_idcs = offroad_mask.nonzero()[0]  # listed ascending, then their verdicts:
        offroad_mask[ttc_agent_idcs] = _offroad(agents, ttc_agent_idcs, area, area_edges)
        ttc_mask &= ~offroad_mask[agent_idcs]
    # the smallest offset per (agent, step); where C_t holds TTC_t is 0, and C_t covers it
    np.minimum.at(ttc, (agent_idcs[ttc_mask], step_idcs[ttc_mask]),
                  sweep.offsets[offset_idcs[ttc_mask]])
    ttc[collision] = np.inf

    collided_mask = collision.any(axis=1)  # (n_agents,)
    if collided_mask.any():
        first_step = np.where(collided_mask, collision.argmax(axis=1), n_steps)
        step = int(first_step.min())
        contact_time[collided_mask] = ego.times[first_step[collided_mask]]
        if step > 0:
            at_step_idcs = (first_step == step).nonzero()[0]
            contact_time[at_step_idcs] = _refine(ego, agents, at_step_idcs, step,
                                                 sweep.half_size, half_sizes[at_step_idcs])
    return Triggers(collision, ttc, contact_time, off_area, hit=True)
