"""The decision policy: from C_t and TTC_t to an action, its reason, and the AEB-Prompt.

Algorithm 1 triggers at step t when C_t or TTC_t < `ttc_threshold` (and, when configured,
when the ego's footprint leaves the drivable area). Each trigger has an *infraction time*:
t for a collision (the first contact refined within its step), t + TTC_t for a TTC trigger,
t for leaving the drivable area.

- `policy = "paper"`: emergency braking iff any step triggered, else normal (Algorithm 1).
- `policy = "graded"` (default): emergency braking when the earliest infraction time is at
  most `emergency_time` (NAVSIM's emergency-brake reference, 2.0 s); early warning for a
  later trigger, or when TTC_t falls below the looser `warning_ttc` (1.7 s, Euro NCAP's
  latest acceptable forward-collision warning) at some step, as long as that infraction is
  at most `warning_horizon_s` ahead (3.0 s: the plan's span; a TTC_t from the last steps
  reaches up to `warning_ttc` past it, earlier than forward-collision warnings fire);
  normal otherwise.

Ties are broken by time, then collision before TTC before drivable area, then by the agent's
order in the request, so the same scene always gives the same decision.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
import shapely

from proto import Action, Scene
from proto.rule import Reason, Rule, RuleDecision
from proto.scene import ring_polygon

from .agents import pack_agents, rollout_table
from .config import RuleConfig
from .ego import rollout_ego, time_grid
from .geometry import convex_edges
from .prompt import aeb_prompt
from .triggers import Triggers, evaluate_triggers, n_offsets, nearby_agents, sweep_ego

__all__ = ["assess", "drivable_area"]

_DEFAULT_CONFIG = RuleConfig()
_NO_REASON = Reason(rule="none")  # frozen: one for every decision on which nothing fired
_RULE_ORDER = {"collision": 0, "ttc": 1, "drivable_area": 2, "warning_ttc": 3}


class _Candidate(NamedTuple):
    infraction_time: float
    rule_rank: int
    agent_index: int
    step: int
    rule: Rule
    ttc: float | None


def drivable_area(scene: Scene) -> shapely.Geometry | None:
    """The union of the scene's drivable-area polygons (each as the scene's validation built
    it, `proto.scene.ring_polygon`).

    The contract admits simple rings with an area only (`proto.Scene`), so no repair is
    needed. Not prepared: it serves one or two predicates per assessment, too few to repay
    building the prepared index.
    """
    rings = scene.drivable_area
    if not rings:
        return None
    if len(rings) == 1:
        return ring_polygon(rings[0])
    return shapely.union_all([ring_polygon(ring) for ring in rings])


def _earliest(trig: Triggers, times: np.ndarray, bound: float, rule: Rule,
              with_collisions: bool) -> _Candidate | None:
    """The earliest infraction among collisions (optional) and TTC_t below `bound`."""
    best: _Candidate | None = None
    if with_collisions and np.isfinite(trig.contact_time).any():
        i = int(np.argmin(trig.contact_time))
        best = _Candidate(float(trig.contact_time[i]), _RULE_ORDER["collision"], i,
                          int(trig.collision[i].argmax()), "collision", None)
    below = trig.ttc < bound  # (n_agents, n_steps)
    if below.any():
        when = np.where(below, times[None, :] + trig.ttc, np.inf)
        i, k = divmod(int(np.argmin(when)), when.shape[1])  # (agent, step)
        cand = _Candidate(float(when[i, k]), _RULE_ORDER[rule], int(i), int(k), rule,
                          float(trig.ttc[i, k]))
        best = cand if best is None else min(best, cand)
    return best


def _clear_for(config: RuleConfig) -> float:
    """[s] how far ahead a normal decision saw no collision: the rollout's horizon, or the
    warning horizon when the graded policy ignores infractions before the horizon's end."""
    if config.policy == "graded":
        return min(config.horizon, config.warning_horizon_s)
    return config.horizon


def assess(scene: Scene, config: RuleConfig | None = None) -> RuleDecision:
    """The rule-based AEB decision for one scene (pure: no I/O, no randomness)."""
    start = time.perf_counter()
    config = (config or _DEFAULT_CONFIG).with_params(scene.params)
    ego = rollout_ego(scene, config)
    grid = time_grid(len(ego.times) - 1 + n_offsets(config), config.dt)
    sweep = sweep_ego(ego, config)
    table = pack_agents(scene.agents)
    nearby = nearby_agents(ego, sweep, table, config)  # (m,) indices into scene.agents
    area = drivable_area(scene)
    area_edges = convex_edges(scene.drivable_area[0]) \
        if scene.drivable_area and len(scene.drivable_area) == 1 else None
    trig = evaluate_triggers(ego, sweep, rollout_table(table, nearby, grid), config, area,
                             area_edges)

    exit_steps = trig.off_area_steps.nonzero()[0]
    exit_time = float(ego.times[exit_steps[0]]) if len(exit_steps) else None
    trigger: _Candidate | None = None
    step_trigger = None
    if trig.hit:  # else nothing below can fire: skip the reductions
        step_trigger = trig.collision.any(axis=0) | (trig.ttc < config.ttc_threshold).any(axis=0)
        trigger = _earliest(trig, ego.times, config.ttc_threshold, "ttc", with_collisions=True)
    if config.brake_on_drivable_area_exit and exit_time is not None:
        step_trigger = trig.off_area_steps if step_trigger is None \
            else step_trigger | trig.off_area_steps
        area_cand = _Candidate(exit_time, _RULE_ORDER["drivable_area"], -1,
                               int(exit_steps[0]), "drivable_area", None)
        trigger = area_cand if trigger is None else min(trigger, area_cand)
    trigger_times = [] if step_trigger is None else \
        [round(t, 6) for t in ego.times[step_trigger].tolist()]

    chosen: _Candidate | None = trigger
    if config.policy == "paper":
        action = Action.EMERGENCY_BRAKING if trigger is not None else Action.NORMAL
    elif trigger is not None and trigger.infraction_time <= config.emergency_time:
        action = Action.EMERGENCY_BRAKING
    elif trigger is not None and trigger.infraction_time <= config.warning_horizon_s:
        action = Action.EARLY_WARNING
    else:  # no trigger within the warning horizon: the earliest TTC_t below warning_ttc
        chosen = _earliest(trig, ego.times, config.warning_ttc, "warning_ttc",
                           with_collisions=False) if trig.hit else None
        if chosen is not None and chosen.infraction_time > config.warning_horizon_s:
            chosen = None
        action = Action.EARLY_WARNING if chosen is not None else Action.NORMAL

    agent = (scene.agents[int(nearby[chosen.agent_index])]
             if chosen and chosen.agent_index >= 0 else None)
    if chosen is None:
        reason = _NO_REASON
    else:
        reason = Reason(rule=chosen.rule, agent_id=agent.id if agent else None,
                        step_time=round(float(ego.times[chosen.step]), 6),
                        infraction_time=round(chosen.infraction_time, 6), ttc=chosen.ttc)
    contact = trig.contact_time
    ttc_value = float(contact.min()) if trig.hit and np.isfinite(contact).any() else None
    return RuleDecision(
        action=action,
        brake=action is Action.EMERGENCY_BRAKING,
        time_to_collision=None if ttc_value is None else round(ttc_value, 6),
        trigger_times=trigger_times,
        critical_agent_id=agent.id if agent else None,
        aeb_prompt=aeb_prompt(action, reason, scene.ego, agent, _clear_for(config)),
        compute_ms=round((time.perf_counter() - start) * 1e3, 4),
        reason=reason,
        policy=config.policy,
        drivable_area_exit_time=exit_time,
    )
