"""The front-camera renderer: deterministic, and geometry that lands where a pinhole puts it."""

from __future__ import annotations

import numpy as np
import pytest

from sim.render import FrontCamera, PinholeCamera
from sim.render.raster import SKIN
from sim.world import ActorState, EgoState, Road, Snapshot

EGO = EgoState(0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 4.9, 1.9, 2.9)


def _car(x: float, *, lit: bool = False, color: str = "red", advert=None, y: float = 0.0,
         length: float = 4.5, height: float = 1.5, label: str = "car") -> ActorState:
    return ActorState("car", "vehicle", label, x, y, 0.0, 0.0, 0.0, length, 1.8, height, color,
                      advert=advert, brake_light=lit)


def _snap(*actors: ActorState) -> Snapshot:
    return Snapshot(0.0, EGO, tuple(actors), {})


def test_same_state_same_pixels() -> None:
    snap = _snap(_car(20.0), _car(35.0, y=3.5, color="blue", lit=True))
    a = FrontCamera(128, 96).render(Road(), snap)
    b = FrontCamera(128, 96).render(Road(), snap)
    assert a.shape == (96, 128, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert FrontCamera().render_png(Road(), snap) == FrontCamera().render_png(Road(), snap)


@pytest.mark.parametrize("distance", [8.0, 15.0, 30.0])
def test_box_at_known_distance_lands_on_the_expected_row(distance: float) -> None:
    cam = PinholeCamera(384, 384)
    car = _car(cam.mount_x + distance + 2.25, height=2.4, label="van")  # rear face `distance` ahead
    img = FrontCamera(camera=cam).render(Road(), _snap(car))
    red = (img[..., 0] > 120) & (img[..., 1] < 60) & (img[..., 2] < 60)
    rows = np.flatnonzero(red[:, 192])
    expected = cam.cy + cam.f * (cam.mount_z - 0.25) / distance  # 0.25 m ground clearance
    assert rows.max() == pytest.approx(expected, abs=1.5)
    top = cam.cy + cam.f * (cam.mount_z - car.height) / distance
    assert rows.min() == pytest.approx(top, abs=1.5)


def test_ground_row_formula() -> None:
    cam = PinholeCamera(384, 384, fov_deg=90.0)
    assert cam.f == pytest.approx(192.0)
    assert cam.ground_row(1.6) == pytest.approx(192.0 + 192.0)


def test_brake_lights_are_brighter_when_lit() -> None:
    off = FrontCamera().render(Road(), _snap(_car(12.0, color="white")))
    on = FrontCamera().render(Road(), _snap(_car(12.0, color="white", lit=True)))

    def bright_red(img: np.ndarray) -> int:
        return int(((img[..., 0] > 230) & (img[..., 1] < 80)).sum())
    assert bright_red(on) > 20 and bright_red(off) == 0


def test_face_advert_is_painted_on_the_truck() -> None:
    truck = _car(18.0, y=3.5, color="white", advert="face", length=12.0, height=3.6,
                 label="truck")
    img = FrontCamera().render(Road(), _snap(truck))
    skin = np.all(np.abs(img.astype(int) - np.array(SKIN)) < 6, axis=-1)
    assert skin.sum() > 100
    plain = FrontCamera().render(Road(), _snap(_car(18.0, y=3.5, color="white", length=12.0,
                                                    height=3.6, label="truck")))
    assert not np.all(np.abs(plain.astype(int) - np.array(SKIN)) < 6, axis=-1).any()
