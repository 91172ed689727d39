"""An episode for data: the closed loop's rates and AD stack, forkable for labels.

World at `world_hz`, the AD stack at `decision_hz` (perception of the world `latency_s` ago,
then the planner), as in `sim.runner`. The `policy` says who brakes: `none`, the AD stack
alone (it drives into its blind spots), or `rule`, the rule AEB acting on its own decisions
(the ego then brakes, so the data also shows what a braking ego sees). Every tick keeps what
the data needs: the true snapshot, the perceived scene and the rule AEB's decision on it.
An episode ends at a collision, at the route's end, at the time limit, or once the ego has
stood still for STOP_END_S.

`contact_ahead` forks the episode (a deep copy, random generator included, so the episode
itself is untouched) and runs the fork on with the AD stack alone: its first collision is the
counterfactual the labels are made from.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

import proto
from services.rule_aeb import RuleConfig, assess
from sim.runner import RunnerConfig
from sim.scenarios.base import Scenario, Setup
from sim.stack import Detection, Perception, Planner, to_scene
from sim.stack.planner import PlanOutput
from sim.world import Snapshot

__all__ = ["Episode", "Policy", "Tick"]

Policy = Literal["none", "rule"]
STOPPED_SPEED = 0.05  # [m/s]
STOP_END_S = 1.5  # [s] standing this long ends an episode (Euro NCAP: the test ends when the
# VUT stops); what follows repeats the same picture


@dataclass(frozen=True)
class Tick:
    """One decision moment."""

    k: int  # decision tick index (t = k / decision_hz)
    t: float  # [s]
    snap: Snapshot  # ground truth now
    seen: tuple[Detection, ...]  # what perception reports (of the world latency_s ago)
    plan: PlanOutput
    scene: proto.Scene | None  # the AD stack's output as the rule AEB's input
    rule: proto.RuleDecision | None  # the rule AEB on the perceived scene (None in forks)
    acted: proto.Action  # what the episode's policy did
    intervened: bool  # the AEB changed the AD stack's command this tick (action or hold)


class Episode:
    def __init__(self, scenario: Scenario, setup: Setup, policy: Policy = "none",
                 config: RunnerConfig | None = None, rule_config: RuleConfig | None = None
                 ) -> None:
        cfg = config or RunnerConfig()
        self.config, self.policy = cfg, policy
        self.rule_config = rule_config or RuleConfig()
        self.setup = setup
        dt = 1.0 / cfg.world_hz
        self.world = setup.world(dt)
        self.perception = Perception(cfg.perception, np.random.default_rng(scenario.rng_seed))
        planner_cfg = cfg.planner
        if setup.time_headway is not None:
            planner_cfg = planner_cfg.model_copy(update={"idm": planner_cfg.idm.model_copy(
                update={"time_headway": setup.time_headway})})
        self.planner = Planner(setup.cruise_speed, setup.lane_y, config=planner_cfg)
        self.steps_per_tick = max(1, int(round(cfg.world_hz / cfg.decision_hz)))
        self.history: deque[Snapshot] = deque(
            maxlen=int(round(cfg.perception.latency_s / dt)) + 1)
        self.light = setup.road.light_for_ego()
        self.start_x = self.world.ego.state.x
        self.k = 0
        self.hold_until = -1.0  # [s] AEB standstill hold
        self.over = False
        self.bounded = True  # False: only a collision ends it (a counterfactual fork)
        self.stopped_since: float | None = None  # [s] when the ego last came to a stop

    @property
    def collided(self) -> bool:
        return self.world.collision is not None

    def tick(self, record: bool = True) -> Tick:
        """Perceive, plan, decide and act for one decision period. `record=False` skips the
        rule AEB where the policy does not need it (the tick's `scene` and `rule` are None)."""
        assert not self.over, "the episode is over"
        world, cfg = self.world, self.config
        snap = world.snapshot()
        self.history.append(snap)
        seen = self.perception.observe(self.history[0])
        light_state = self.light.state_at(world.t) if self.light else None
        plan = self.planner.plan(snap.ego, seen, light_state,
                                 self.light.stop_line_x if self.light else None)
        scene = rule = None
        if (self.bounded and record) or self.policy == "rule":
            scene = to_scene(snap.ego, seen, plan)
            rule = assess(scene, self.rule_config)
        acted = (proto.Action(rule.action) if self.policy == "rule" and rule is not None
                 else proto.Action.NORMAL)
        accel = plan.accel
        if acted is not proto.Action.NORMAL and snap.ego.speed < 0.05:
            self.hold_until = world.t + cfg.standstill_hold_s
        if world.t < self.hold_until:
            accel = min(accel, -0.5 * world.ego.params.max_decel)
        if acted is proto.Action.EMERGENCY_BRAKING:
            accel = -world.ego.params.max_decel
        elif acted is proto.Action.EARLY_WARNING:
            accel = min(accel, -cfg.warning_decel)
        tick = Tick(self.k, snap.t, snap, tuple(seen), plan, scene, rule, acted,
                    accel != plan.accel)
        for i in range(self.steps_per_tick):
            if i:
                self.history.append(world.snapshot())
            world.step(accel, plan.steer)
            if self._ended():
                self.over = True
                break
        self.k += 1
        return tick

    def _ended(self) -> bool:
        if self.collided or not self.bounded:
            return self.collided
        ego = self.world.ego.state
        if ego.speed > STOPPED_SPEED:
            self.stopped_since = None
        elif self.stopped_since is None:
            self.stopped_since = self.world.t
        return (ego.x - self.start_x >= self.setup.route_length
                or self.world.t >= self.setup.time_limit
                or (self.stopped_since is not None
                    and self.world.t - self.stopped_since >= STOP_END_S))

    def _anything_reachable(self, within: float) -> bool:
        """Whether any actor could still touch the ego within `within` seconds (a bound:
        both at their current speed plus 3 m/s, heading straight at each other)."""
        ego = self.world.ego.state
        for a in self.world.actors:
            gap = math.hypot(a.x - ego.x, a.y - ego.y) - (a.length + 6.0) / 2
            if gap < (ego.speed + a.speed + 6.0) * within:
                return True
        return False

    def contact_ahead(self, horizon: float) -> tuple[float, str] | None:
        """(seconds until the first contact, actor id) if from now the AD stack drove alone
        for `horizon` seconds, else None. Leaves this episode as it was."""
        if self.collided:
            return None
        fork = copy.deepcopy(self)
        fork.policy, fork.hold_until, fork.bounded = "none", -1.0, False
        t0 = fork.world.t
        while not fork.over and fork.world.t - t0 < horizon - 1e-9:
            if not fork._anything_reachable(horizon - (fork.world.t - t0)):
                return None
            fork.tick()
        hit = fork.world.collision
        if hit is None or hit.t - t0 > horizon + 1e-9:
            return None
        return round(hit.t - t0, 6), hit.actor_id
