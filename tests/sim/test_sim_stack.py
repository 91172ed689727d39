"""The imperfect AD stack: occlusion, false positives, confirmation, and the planner's habits."""

from __future__ import annotations

import numpy as np
import pytest

from sim.stack import Detection, Perception, PerceptionConfig, Planner, to_scene
from sim.world import ActorState, EgoState, Snapshot

EGO = EgoState(0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 4.9, 1.9, 2.9)
SURE = PerceptionConfig(p_detect_vehicle=1.0, p_detect_vru=1.0, fp_probability=1.0,
                        min_hits=1)


def _ped(x: float, y: float) -> ActorState:
    return ActorState("ped", "pedestrian", "adult", x, y, 1.5708, 1.4, 0.0, 0.35, 0.55, 1.8,
                      "blue", occludes=False)


def _veh(aid: str, x: float, y: float, *, speed: float = 0.0, advert=None,
         length: float = 4.5, width: float = 1.8, label: str = "car") -> ActorState:
    return ActorState(aid, "vehicle", label, x, y, 0.0, speed, 0.0, length, width, 1.8,
                      "white", advert=advert)


def _ids(dets: list[Detection]) -> set[str]:
    return {d.id for d in dets}


def test_a_pedestrian_behind_a_van_is_not_detected() -> None:
    hidden = Snapshot(0.0, EGO, (_veh("van", 20.0, -2.9, length=6.0, width=2.1),
                                 _ped(24.0, -3.2)), {})
    open_ = Snapshot(0.0, EGO, (_ped(24.0, -3.2),), {})
    assert _ids(Perception(SURE).observe(hidden)) == {"van"}
    assert _ids(Perception(SURE).observe(open_)) == {"ped"}


def test_out_of_range_is_not_detected() -> None:
    far = Snapshot(0.0, EGO, (_veh("car", 60.0, 0.0),), {})
    assert Perception(SURE).observe(far) == []


def test_the_printed_face_is_a_phantom_pedestrian() -> None:
    truck = _veh("truck", 25.0, 3.5, speed=8.0, advert="face", length=12.0, width=2.5,
                 label="truck")
    dets = Perception(SURE).observe(Snapshot(0.0, EGO, (truck,), {}))
    phantom = [d for d in dets if d.false_positive]
    assert len(phantom) == 1 and phantom[0].category == "pedestrian"
    assert phantom[0].y < 3.5 - 1.25  # on the ego's side of the truck, stepping towards it
    plain = _veh("truck", 25.0, 3.5, speed=8.0, length=12.0, width=2.5, label="truck")
    assert not any(d.false_positive for d in
                   Perception(SURE).observe(Snapshot(0.0, EGO, (plain,), {})))


def test_tracks_need_consecutive_hits_and_seeds_reproduce() -> None:
    snap = Snapshot(0.0, EGO, (_veh("car", 20.0, 0.0),), {})
    p = Perception(PerceptionConfig(p_detect_vehicle=1.0, min_hits=2))
    assert p.observe(snap) == []
    assert _ids(p.observe(snap)) == {"car"}
    a = Perception(rng=np.random.default_rng(3)).observe(snap)
    b = Perception(rng=np.random.default_rng(3)).observe(snap)
    assert a == b


def _det(aid: str, x: float, speed: float, category: str = "vehicle") -> Detection:
    return Detection(aid, category, "car", x, 0.0, 0.0, speed, 4.5, 1.8, "white", 0.0)


def test_planner_waypoints_and_its_blind_spot_for_stationary_targets() -> None:
    planner = Planner(cruise_speed=10.0)
    out = planner.plan(EGO, [_det("parked", 15.0, 0.0)])
    assert [p[0] for p in out.waypoints] == pytest.approx([0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
    assert out.lead_id is None and out.accel >= 0.0  # never seen moving: ignored
    follow = Planner(cruise_speed=10.0)
    follow.plan(EGO, [_det("lead", 15.0, 5.0)])  # seen moving ...
    out = follow.plan(EGO, [_det("lead", 12.0, 0.0)])  # ... then stopped: still a lead
    assert out.lead_id == "lead" and out.accel == pytest.approx(-3.5)


def test_scene_is_in_the_ego_frame() -> None:
    ego = EgoState(100.0, 2.0, 0.0, 10.0, 0.0, 0.0, 4.9, 1.9, 2.9)
    dets = [Detection("car", "vehicle", "car", 120.0, 2.5, 0.0, 3.0, 4.5, 1.8, "red", 0.0)]
    planner = Planner(cruise_speed=10.0, lane_y=2.0)
    scene = to_scene(ego, dets, planner.plan(ego, dets))
    assert scene.ego.x == 0.0 and scene.ego.y == 0.0
    assert scene.agents[0].x == pytest.approx(20.0) and scene.agents[0].y == pytest.approx(0.5)
    assert scene.agents[0].attributes.color == "red"
    assert len(scene.plan) == 6 and scene.plan[0].x > 0.0


def test_public_surface() -> None:
    import sim
    for name in sim.__all__:
        assert getattr(sim, name) is not None, name


def test_ground_truth_hazard_label() -> None:
    from sim.labels import ground_truth_ttc
    ahead = Snapshot(0.0, EGO, (_veh("car", 15.0, 0.0),), {})  # 10.3 m gap at 10 m/s
    assert ground_truth_ttc(ahead) == pytest.approx(1.1)
    beside = Snapshot(0.0, EGO, (_veh("car", 15.0, 3.5),), {})
    assert ground_truth_ttc(beside) is None
    # the plan swerves into the next lane: a hazard only along the plan
    plan = tuple((0.5 * k, 5.0 * k, min(3.5, 1.0 * k), 0.0) for k in range(1, 7))
    assert ground_truth_ttc(beside, plan=plan) is not None
