"""The broad phase may only drop agents that cannot matter: every box of every agent's
rollout lies inside its reach bounds, and filtering never changes a decision."""

from __future__ import annotations

import numpy as np
import pytest
import rule_scenes
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from test_rule_properties import agents as agent_strategy
from test_rule_properties import scenes

from proto import Agent, Scene
from services.rule_aeb import RuleConfig, assess
from services.rule_aeb import decide as decide_module
from services.rule_aeb import triggers as triggers_module
from services.rule_aeb.agents import pack_agents, reach_bounds, rollout_table
from services.rule_aeb.ego import rollout_ego
from services.rule_aeb.geometry import box_corners


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 10_000), min_size=1, max_size=8).flatmap(
    lambda ids: st.tuples(*[agent_strategy(i) for i in range(len(ids))])),
    st.sampled_from([1.0, 3.0, 4.6, 8.0]))
def test_reach_bounds_hold_every_rolled_out_box(agents: tuple, horizon: float) -> None:
    table = pack_agents(list(agents))
    times = np.linspace(0.0, horizon, 47)
    roll = rollout_table(table, np.arange(len(agents)), times)
    corners = box_corners(roll.poses, roll.length[:, None], roll.width[:, None])
    box = reach_bounds(table, horizon)
    lo = np.stack((box.x - box.half_x, box.y - box.half_y), axis=-1)
    hi = np.stack((box.x + box.half_x, box.y + box.half_y), axis=-1)
    assert np.all(box.half_x >= 0) and np.all(box.half_y >= 0)
    assert np.all(corners.min(axis=(1, 2)) >= lo - 1e-6)
    assert np.all(corners.max(axis=(1, 2)) <= hi + 1e-6)


@pytest.fixture()
def broad_phase_always(monkeypatch: pytest.MonkeyPatch) -> None:
    """The reach boxes tested in every scene, however few its agents."""
    monkeypatch.setattr(triggers_module, "BROAD_PHASE_MIN_AGENTS", 0)


@settings(max_examples=80, deadline=None)
@given(scenes())
def test_the_broad_phase_never_changes_a_decision(scene: Scene) -> None:
    with pytest.MonkeyPatch.context() as patch:  # the reach boxes tested however few agents
        patch.setattr(triggers_module, "BROAD_PHASE_MIN_AGENTS", 0)
        filtered = assess(scene)

    def everyone(ego, sweep, table, config):  # noqa: ANN001, ANN202  (no broad phase at all)
        idcs = np.arange(len(table.state))
        behind = triggers_module._from_behind(ego.poses[0], table.state[idcs, :2],
                                              np.radians(config.rear_angle_deg))
        return idcs[~behind]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(decide_module, "nearby_agents", everyone)
        unfiltered = assess(scene)
    keys = {"compute_ms"}
    assert filtered.model_dump(exclude=keys) == unfiltered.model_dump(exclude=keys)


def _nearby_ids(agents: list[Agent]) -> list[str]:
    sc = rule_scenes.scene(10.0, agents)
    config = RuleConfig()
    ego = rollout_ego(sc, config)
    near = triggers_module.nearby_agents(ego, triggers_module.sweep_ego(ego, config),
                                         pack_agents(sc.agents), config)
    return [sc.agents[i].id for i in near]


def _near_far_beside_behind() -> list[Agent]:
    vehicle = rule_scenes.vehicle
    return [vehicle("near", 20.0, 0.0), vehicle("far", 300.0, 0.0),
            vehicle("beside", 10.0, 40.0), vehicle("behind", -30.0, 0.0)]


def test_far_agents_are_dropped(broad_phase_always: None) -> None:
    assert _nearby_ids(_near_far_beside_behind()) == ["near"]


def test_a_scene_with_few_agents_keeps_all_but_those_behind() -> None:
    assert len(_near_far_beside_behind()) < triggers_module.BROAD_PHASE_MIN_AGENTS
    assert _nearby_ids(_near_far_beside_behind()) == ["near", "far", "beside"]


def test_a_crowded_scene_drops_the_far_agents() -> None:
    crowd = [rule_scenes.vehicle(f"far-{i}", 300.0 + 10 * i, 0.0)
             for i in range(triggers_module.BROAD_PHASE_MIN_AGENTS)]
    assert _nearby_ids([*_near_far_beside_behind(), *crowd]) == ["near"]


@settings(max_examples=300, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(0.1, 100.0), st.floats(-4.0, 4.0),
       st.floats(90.0, 179.0), st.floats(-50.0, 50.0), st.floats(-50.0, 50.0))
def test_from_behind_means_a_bearing_beyond_the_rear_angle(bearing: float, distance: float,
                                                           heading: float, rear_deg: float,
                                                           x0: float, y0: float) -> None:
    rear = np.radians(rear_deg)
    assume(abs(abs(bearing) - rear) > 1e-6)  # the boundary itself is a matter of rounding
    xy = np.array([[x0 + distance * np.cos(heading + bearing),
                    y0 + distance * np.sin(heading + bearing)]])
    behind = triggers_module._from_behind(np.array([x0, y0, heading]), xy, rear)
    assert bool(behind[0]) == (abs(bearing) > rear)
