"""Metric terms, one by one (REFERENCE.md section 4)."""

from __future__ import annotations

import pytest

from sim.metrics import NCAP_POINTS, driving_score, emergency_onsets, ncap_colour, route_completion


@pytest.mark.parametrize(("speed", "rel", "colour"), [
    (10, None, "green"), (20, 0.0, "green"), (20, 3.0, "red"),
    (30, 8.0, "brown"), (30, 12.0, "red"),
    (40, 9.0, "orange"), (40, 18.0, "brown"), (40, 25.0, "red"),
    (50, 5.0, "yellow"), (60, 15.0, "orange"), (80, 30.0, "brown"), (80, 31.0, "red"),
])
def test_ncap_2026_colours(speed: float, rel: float | None, colour: str) -> None:
    assert ncap_colour(speed, rel) == colour


def test_ncap_points() -> None:
    assert NCAP_POINTS == {"green": 1.0, "yellow": 0.75, "orange": 0.5, "brown": 0.25,
                           "red": 0.0}


def test_driving_score_multiplies_the_carla_penalties() -> None:
    assert driving_score(1.0, []) == (1.0, 1.0)
    assert driving_score(0.8, ["collision_pedestrian"])[0] == pytest.approx(0.4)
    assert driving_score(1.0, ["collision_vehicle", "red_light"])[0] == pytest.approx(0.42)
    assert driving_score(1.0, ["collision_static"])[1] == pytest.approx(0.65)


def test_route_completion() -> None:
    assert route_completion("route_completed", 50.0, 100.0) == 1.0
    assert route_completion("stopped", 10.0, 100.0) == 1.0
    assert route_completion("collision", 40.0, 100.0) == pytest.approx(0.4)
    assert route_completion("timeout", 140.0, 100.0) == 1.0


def test_emergency_onsets() -> None:
    acts = ["normal", "emergency_braking", "emergency_braking", "early_warning",
            "emergency_braking"]
    assert emergency_onsets(acts) == [1, 4]
