"""Counterfactual labels of hand-built episodes, and the thresholds."""

from __future__ import annotations

import pytest

from proto import Action
from sim.scenarios.base import Scenario, Setup, vehicle
from sim.scenarios.free import free_suite
from sim.scenarios.paper import paper_suite
from sim.world import BicycleState, Road
from training.data.labels import EMERGENCY_S, WARNING_S, label_for
from training.data.rollout import Episode

EGO_FRONT = 2.45  # [m] the ego's half length


def _stopped_car_ahead(seconds: float, speed: float = 15.0) -> Episode:
    """A stopped car whose rear is `seconds` ahead of the ego's front at `speed`."""
    def builder(sc: Scenario) -> Setup:
        rear = EGO_FRONT + speed * seconds
        car = vehicle("stopped", rear + 2.25, 0.0, 0.0, color="red")
        return Setup(Road(), [car], BicycleState(speed=speed), speed, route_length=200.0,
                     time_limit=20.0)
    sc = Scenario("stopped-car", "test", "test", speed * 3.6, builder)
    return Episode(sc, sc.build())


@pytest.mark.parametrize(("contact", "label"), [
    (None, Action.NORMAL), (0.0, Action.EMERGENCY_BRAKING), (EMERGENCY_S, Action.EMERGENCY_BRAKING),
    (EMERGENCY_S + 0.05, Action.EARLY_WARNING), (WARNING_S, Action.EARLY_WARNING),
    (WARNING_S + 0.05, Action.NORMAL)])
def test_thresholds(contact, label) -> None:
    assert label_for(contact) is label


def test_a_stopped_car_one_second_ahead_is_emergency_braking() -> None:
    ep = _stopped_car_ahead(1.0)
    ahead = ep.contact_ahead(WARNING_S)
    assert ahead is not None and ahead[1] == "stopped"
    assert ahead[0] == pytest.approx(1.0, abs=0.15)
    assert label_for(ahead[0]) is Action.EMERGENCY_BRAKING


def test_a_stopped_car_two_and_a_half_seconds_ahead_is_an_early_warning() -> None:
    ahead = _stopped_car_ahead(2.5).contact_ahead(WARNING_S)
    assert ahead is not None and label_for(ahead[0]) is Action.EARLY_WARNING


def test_the_fork_leaves_the_episode_untouched() -> None:
    ep = _stopped_car_ahead(1.0)
    ep.tick()
    before = (ep.world.t, ep.world.ego.state.x, ep.k)
    assert ep.contact_ahead(WARNING_S) is not None
    assert (ep.world.t, ep.world.ego.state.x, ep.k) == before
    assert ep.world.collision is None


def test_the_face_truck_is_normal_although_the_rule_fires() -> None:
    sc = next(s for s in paper_suite() if s.family == "paper-face-truck")
    ep = Episode(sc, sc.build())
    labels, rule_actions, phantoms = set(), set(), False
    while not ep.over and ep.world.t < 8.0:
        if ep.k % 5 == 0:
            ahead = ep.contact_ahead(WARNING_S)
            labels.add(label_for(ahead[0] if ahead else None))
        tick = ep.tick()
        rule_actions.add(Action(tick.rule.action))
        phantoms |= any(d.false_positive for d in tick.seen)
    assert labels == {Action.NORMAL}
    assert phantoms and Action.EMERGENCY_BRAKING in rule_actions


def test_a_cruise_is_normal() -> None:
    sc = next(s for s in free_suite() if s.family == "free-cruise")
    ep = Episode(sc, sc.build())
    for _ in range(30):
        assert ep.contact_ahead(WARNING_S) is None
        for _ in range(3):
            ep.tick()
