"""Weather, light and scene in the rendered frame; 2-D boxes from the renderer's projection."""

from __future__ import annotations

import numpy as np
import pytest

from sim.render import Environment, FrontCamera
from sim.world import COLORS, ActorState, EgoState, Intersection, Road, Snapshot

EGO = EgoState(0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 4.9, 1.9, 2.9)


def _car(aid: str, x: float, y: float, color: str, *, lit: bool = False) -> ActorState:
    return ActorState(aid, "vehicle", "car", x, y, 0.0, 0.0, -1.0 if lit else 0.0, 4.5, 1.8,
                      1.5, color, brake_light=lit)


def _snap(*actors: ActorState, t: float = 0.0) -> Snapshot:
    return Snapshot(t, EGO, tuple(actors), {})


def _render(env: Environment, *actors: ActorState, road: Road | None = None) -> np.ndarray:
    return FrontCamera(192, 192, environment=env).render(road or Road(), _snap(*actors))


def test_the_default_environment_is_the_original_look() -> None:
    snap = _snap(_car("a", 20.0, 0.0, "red"))
    assert np.array_equal(FrontCamera(128, 128).render(Road(), snap),
                          FrontCamera(128, 128, environment=Environment()).render(Road(), snap))


def test_night_is_darker_but_lit_brake_lights_stay_bright() -> None:
    car = _car("a", 15.0, 0.0, "white", lit=True)
    day = _render(Environment(), car)
    night = _render(Environment(light="night"), car)
    assert night.mean() < 0.5 * day.mean()
    bright_red = (night[..., 0] > 230) & (night[..., 1] < 80)
    assert bright_red.sum() > 5


def test_fog_fades_a_distant_car_towards_grey() -> None:
    far = _car("a", 60.0, 0.0, "red")
    clear = _render(Environment(), far)
    fog = _render(Environment(weather="foggy"), far)

    def redness(img: np.ndarray) -> float:
        return float((img[..., 0].astype(int) - img[..., 1]).max())
    assert redness(fog) < 0.6 * redness(clear)


@pytest.mark.parametrize("weather", ["rainy", "snowy"])
def test_precipitation_is_drawn_and_reproducible(weather: str) -> None:
    env = Environment(weather=weather)
    cam = FrontCamera(128, 128, environment=env)
    a = cam.render(Road(), _snap(t=1.0))
    assert np.array_equal(a, cam.render(Road(), _snap(t=1.0)))
    assert not np.array_equal(a, cam.render(Road(), _snap(t=1.1)))  # it falls


def test_urban_scenes_have_buildings_rural_ones_fields() -> None:
    urban = _render(Environment(scene="urban"))
    rural = _render(Environment(scene="rural"))
    above_horizon = slice(40, 95)
    assert not np.array_equal(urban[above_horizon], rural[above_horizon])
    green = (rural[..., 1] > rural[..., 0] + 20) & (rural[..., 1] > rural[..., 2] + 20)
    assert green.sum() > 0 and ((urban[..., 1] > urban[..., 0] + 20)
                                & (urban[..., 1] > urban[..., 2] + 20)).sum() < green.sum()


def test_an_intersection_paints_crosswalks() -> None:
    road = Road(intersection=Intersection(40.0))
    plain, junction = _render(Environment(), road=Road()), _render(Environment(), road=road)
    assert not np.array_equal(plain, junction)


@pytest.mark.parametrize("env", [Environment(), Environment("rainy", "day", "urban")])
def test_boxes_land_on_their_objects(env: Environment) -> None:
    red, blue = _car("red", 18.0, 0.0, "red"), _car("blue", 30.0, 3.5, "blue")
    cam = FrontCamera(384, 384, environment=env)
    snap = _snap(red, blue)
    img = cam.render(Road(), snap).astype(int)
    for actor in (red, blue):
        box = cam.box_of(snap, actor)
        assert box is not None
        x0, y0, x1, y1 = box
        target = np.array(COLORS[actor.color])
        close = np.abs(img - target).sum(axis=-1) < 80  # the body's shades
        inside = close[y0:y1 + 1, x0:x1 + 1]
        assert inside.mean() > 0.3, f"{actor.id}: box {box} is not on the car"
        assert inside.sum() >= 0.95 * close.sum(), f"{actor.id}: the car spills out of {box}"


def test_no_box_behind_the_camera_or_out_of_view() -> None:
    cam = FrontCamera(128, 128)
    assert cam.box_of(_snap(), _car("behind", -10.0, 0.0, "red")) is None
    assert cam.box_of(_snap(), _car("aside", 2.0, 40.0, "red")) is None


def test_precipitation_differs_between_seeds() -> None:
    env = Environment(weather="rainy")
    a = FrontCamera(96, 96, environment=env, seed=1).render(Road(), _snap(t=2.0))
    b = FrontCamera(96, 96, environment=env, seed=2).render(Road(), _snap(t=2.0))
    assert not np.array_equal(a, b)
