"""The closed loop: world at `world_hz`, AD stack and AEB decision at `decision_hz`.

Each decision tick: perception observes the world as it was `latency_s` ago, the planner
plans (6 waypoints at 0.5 s), the scene (and, when the decider wants it, the rendered front
frame) goes to the decider, and the returned action drives the ego until the next tick:

    normal              the planner's acceleration and steering
    early_warning       partial braking: min(planner, -warning_decel), 2 m/s^2 (a pre-brake stage)
    emergency_braking   full braking: the friction limit

`open_loop=True` holds the test speed with no stack at all: the protocols' "would be hit"
check. The run ends at the first collision, at the route's end, at the protocol's end
(e.g. CCRm: speed matched), when the ego has stood still for `stop_hold_s` (Euro NCAP: the
test ends when the VUT stops) or at the scenario's time limit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

import proto
from sim.scenarios.base import Scenario
from sim.stack import Detection, Perception, PerceptionConfig, Planner, PlannerConfig, to_scene
from sim.world import Collision, Snapshot

from .deciders import Decider
from .labels import ground_truth_ttc

__all__ = ["DecisionRecord", "RunnerConfig", "ScenarioLog", "ground_truth_ttc", "run_scenario"]


class RunnerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    world_hz: float = Field(20.0, gt=0, description="[Hz] Bench2Drive evaluates at 20 Hz")
    decision_hz: float = Field(10.0, gt=0, description="[Hz] AD stack and AEB rate")
    warning_decel: float = Field(2.0, gt=0, description="[m/s^2] early warning: partial "
                                 "braking, a pre-brake stage below comfort deceleration")
    stop_hold_s: float = Field(0.5, gt=0, description="[s] standing still this long ends a test "
                               "(Euro NCAP: the test ends when the VUT stops)")
    stop_speed: float = Field(0.5, ge=0, description="[m/s] a mean speed below this (about "
                              "2 km/h) over stop_hold_s counts as stopped for the test's end")
    standstill_hold_s: float = Field(2.0, ge=0, description="[s] after an AEB action stops the "
                                     "ego, the brakes hold this long (AEB standstill hold)")
    open_loop: bool = Field(False, description="hold the test speed, no stack, no AEB")
    frame_width: int = Field(384, ge=16, description="[px]")
    frame_height: int = Field(384, ge=16, description="[px]")
    hazard_horizon: float = Field(3.0, gt=0, description="[s] ground-truth hazard look-ahead")
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    realtime: bool = Field(False, description="pace the simulated clock to the wall clock "
                           "(over HTTP, so the MLLM's latency means what it would on the road)")
    keep_frames: bool = Field(False, description="keep the key frame's PNG in the log")


@dataclass(frozen=True)
class DecisionRecord:
    t: float  # [s]
    action: str
    source: str
    brake_signal: float
    rule_action: str | None
    ttc: float | None  # [s] the rule's time to collision
    critical_agent_id: str | None
    fallback_reason: str | None
    gt_ttc: float | None  # [s] ground truth: constant-velocity contact within the horizon
    planner_reason: str
    ego_speed: float  # [m/s]
    latency_ms: float  # wall clock of the decider call


@dataclass
class ScenarioLog:
    scenario: Scenario
    config_name: str
    route_length: float
    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    accel: list[float] = field(default_factory=list)
    action: list[str] = field(default_factory=list)
    decisions: list[DecisionRecord] = field(default_factory=list)
    collision: Collision | None = None
    end_reason: str = ""
    progress: float = 0.0  # [m]
    red_light_violation: bool = False
    key_snapshot: Snapshot | None = None
    key_detections: tuple[Detection, ...] = ()
    key_plan: tuple[tuple[float, float, float, float], ...] = ()
    key_frame_png: bytes | None = None
    wall_s: float = 0.0
    road: object = None  # the scenario's Road (for rendering the key frame in the report)


def run_scenario(scenario: Scenario, decider: Decider | None, config: RunnerConfig | None = None,
                 config_name: str = "none") -> ScenarioLog:
    """One closed-loop run; `decider=None` is the AD stack alone (configuration none)."""
    cfg = config or RunnerConfig()
    setup = scenario.build()
    dt = 1.0 / cfg.world_hz
    world = setup.world(dt)
    rng = np.random.default_rng(scenario.rng_seed)
    perception = Perception(cfg.perception, rng)
    planner_cfg = cfg.planner
    if setup.time_headway is not None:
        planner_cfg = planner_cfg.model_copy(update={"idm": planner_cfg.idm.model_copy(
            update={"time_headway": setup.time_headway})})
    planner = Planner(setup.cruise_speed, setup.lane_y, config=planner_cfg)
    log = ScenarioLog(scenario, config_name, setup.route_length, road=setup.road)
    steps_per_tick = max(1, int(round(cfg.world_hz / cfg.decision_hz)))
    lag_steps = int(round(cfg.perception.latency_s / dt))
    history: list[Snapshot] = []
    start_x = world.ego.state.x
    accel_cmd, steer_cmd = 0.0, 0.0
    action = proto.Action.NORMAL
    hold_until = -1.0  # [s] AEB standstill hold
    max_steps = int(round(setup.time_limit / dt))
    stream_id = f"sim-{scenario.name}-{config_name}"[:128]
    camera = None  # the front camera, built when a decider first wants a frame
    light = setup.road.light_for_ego()
    if decider is not None:
        decider.reset()
    t_wall = time.perf_counter()
    for step in range(max_steps):
        snap = world.snapshot()
        history.append(snap)
        if len(history) > lag_steps + 1:
            history.pop(0)
        if step % steps_per_tick == 0 and not cfg.open_loop:
            if cfg.realtime:
                ahead = world.t - (time.perf_counter() - t_wall)
                if ahead > 0:
                    time.sleep(ahead)
            seen = perception.observe(history[0])
            light_state = light.state_at(world.t) if light else None
            plan = planner.plan(snap.ego, seen, light_state,
                                light.stop_line_x if light else None)
            accel_cmd, steer_cmd = plan.accel, plan.steer
            record = None
            if decider is not None:
                request = proto.DecideRequest(stream_id=stream_id, timestamp=round(world.t, 6),
                                              scene=to_scene(snap.ego, seen, plan))
                if decider.wants_frame(request):
                    if camera is None:
                        from sim.render import FrontCamera  # rendering only when wanted
                        camera = FrontCamera(cfg.frame_width, cfg.frame_height)
                    request = proto.DecideRequest(stream_id=stream_id,
                                                  timestamp=request.timestamp,
                                                  scene=request.scene,
                                                  frame=camera.render_b64(setup.road, snap))
                t0 = time.perf_counter()
                resp = decider.decide(request)
                lat = (time.perf_counter() - t0) * 1e3
                action = proto.Action(resp.action)
                record = DecisionRecord(
                    world.t, action.value, proto.Source(resp.source).value,
                    float(resp.brake_signal), proto.Action(resp.rule.action).value,
                    resp.rule.time_to_collision, resp.rule.critical_agent_id,
                    resp.fallback_reason.value if resp.fallback_reason else None,
                    ground_truth_ttc(snap, cfg.hazard_horizon, plan=plan.waypoints), plan.reason,
                    snap.ego.speed, lat)
            else:
                record = DecisionRecord(world.t, "normal", "none", 0.0, None, None, None, None,
                                        ground_truth_ttc(snap, cfg.hazard_horizon,
                                                         plan=plan.waypoints),
                                        plan.reason, snap.ego.speed, 0.0)
            log.decisions.append(record)
            if action is not proto.Action.NORMAL and snap.ego.speed < 0.05:
                hold_until = world.t + cfg.standstill_hold_s
            if world.t < hold_until:
                accel_cmd = min(accel_cmd, -0.5 * world.ego.params.max_decel)
            if action is proto.Action.EMERGENCY_BRAKING:
                accel_cmd = -world.ego.params.max_decel
            elif action is proto.Action.EARLY_WARNING:
                accel_cmd = min(accel_cmd, -cfg.warning_decel)
            if log.key_snapshot is None and action is not proto.Action.NORMAL:
                _keep_key(log, snap, seen, plan.waypoints, cfg, setup)
        elif cfg.open_loop:
            accel_cmd, steer_cmd = 0.0, 0.0
        log.t.append(world.t)
        log.x.append(snap.ego.x)
        log.speed.append(snap.ego.speed)
        log.accel.append(snap.ego.accel)
        log.action.append(action.value)
        world.step(accel_cmd, steer_cmd)
        ego = world.ego.state
        if light is not None and not log.red_light_violation:
            front_before = snap.ego.x + snap.ego.length / 2
            front_now = ego.x + snap.ego.length / 2
            if front_before < light.stop_line_x <= front_now and light.state_at(world.t) == "red":
                log.red_light_violation = True
        hold_steps = max(1, int(round(cfg.stop_hold_s / dt)))
        stood = (len(log.x) >= hold_steps
                 and ego.x - log.x[-hold_steps] < cfg.stop_speed * cfg.stop_hold_s)
        end = None
        if world.collision is not None:
            end = "collision"
        elif ego.x - start_x >= setup.route_length:
            end = "route_completed"
        elif setup.done is not None and setup.done(world.snapshot()):
            end = "protocol_end"
        elif scenario.stop_completes and stood:
            front = ego.x + snap.ego.length / 2
            near = setup.conflict_x is None or setup.conflict_x - front <= setup.stop_zone
            end = "stopped" if near else "stopped_early"
        if end:
            log.end_reason = end
            break
    else:
        log.end_reason = "timeout"
    log.collision = world.collision
    log.progress = world.ego.state.x - start_x
    if log.key_snapshot is None:
        _keep_key(log, world.snapshot(), [], (), cfg, setup)
    log.wall_s = time.perf_counter() - t_wall
    return log


def _keep_key(log: ScenarioLog, snap: Snapshot, seen, waypoints, cfg: RunnerConfig,
              setup) -> None:
    log.key_snapshot = snap
    log.key_detections = tuple(seen)
    log.key_plan = tuple(waypoints)
    if cfg.keep_frames:
        from sim.render import FrontCamera
        log.key_frame_png = FrontCamera(cfg.frame_width, cfg.frame_height).render_png(
            setup.road, snap)
