"""Rasterise a world snapshot into the front-camera RGB frame (Pillow). Deterministic.

Painter's algorithm: sky and terrain, the road's ground paint (road, shoulder, sidewalks,
lane markings, crosswalks, stop line), then objects far to near as shaded 3-D boxes with
their details: brake lights on vehicles (bright when lit), heads on pedestrians, wheels on
bicycles, lamps on traffic lights, and the face printed on a truck (the paper's case b).
"""

from __future__ import annotations

import base64
import io
import math

import numpy as np
from PIL import Image, ImageDraw

from sim.world import COLORS, ActorState, Road, Snapshot

from .camera import PinholeCamera

__all__ = ["FrontCamera"]

GROUND = {"road": (70, 70, 74), "shoulder": (92, 90, 88), "sidewalk": (160, 156, 148),
          "marking": (235, 235, 235), "marking_yellow": (225, 185, 40)}
SKY_TOP, SKY_HORIZON, TERRAIN = (96, 150, 215), (190, 215, 238), (96, 128, 72)
SKIN = (224, 182, 150)
LIGHT_RGB = {"green": (40, 230, 90), "yellow": (250, 200, 30), "red": (240, 40, 40)}
MAX_DIST = 150.0  # [m] nothing farther is drawn


def _box_faces(x: float, y: float, heading: float, length: float, width: float,
               z0: float, z1: float) -> list[tuple[str, np.ndarray]]:
    """Faces (name, (4, 3) world corners) of an oriented box."""
    c, s = math.cos(heading), math.sin(heading)
    hl, hw = length / 2, width / 2

    def p(lx: float, ly: float, z: float) -> list[float]:
        return [x + lx * c - ly * s, y + lx * s + ly * c, z]

    rr, fr, fl, rl = (-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)
    faces = {
        "rear": [rl, rr], "front": [fr, fl], "right": [rr, fr], "left": [fl, rl],
    }
    out = []
    for name, (a, b) in faces.items():
        out.append((name, np.array([p(*a, z0), p(*b, z0), p(*b, z1), p(*a, z1)])))
    out.append(("top", np.array([p(*rr, z1), p(*fr, z1), p(*fl, z1), p(*rl, z1)])))
    return out


def _shade(rgb: tuple[int, int, int], k: float) -> tuple[int, int, int]:
    return tuple(int(max(0, min(255, round(v * k)))) for v in rgb)  # type: ignore[return-value]


class FrontCamera:
    def __init__(self, width: int = 384, height: int = 384,
                 camera: PinholeCamera | None = None) -> None:
        self.camera = camera or PinholeCamera(width, height)

    # -- public ----------------------------------------------------------------------------
    def render(self, road: Road, snap: Snapshot) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return np.asarray(self.render_image(road, snap))

    def render_png(self, road: Road, snap: Snapshot) -> bytes:
        buf = io.BytesIO()
        self.render_image(road, snap).save(buf, format="PNG", optimize=False)
        return buf.getvalue()

    def render_b64(self, road: Road, snap: Snapshot, fmt: str = "PNG") -> str:
        """The frame as base64. PNG by default: these flat-shaded frames compress to a few kB
        losslessly, while JPEG's chroma subsampling erases distant brake lights (the cue of
        the paper's case a); JPEG is written without chroma subsampling."""
        buf = io.BytesIO()
        img = self.render_image(road, snap)
        if fmt == "JPEG":
            img.save(buf, format="JPEG", quality=95, subsampling=0)
        else:
            img.save(buf, format="PNG")
        return base64.b64encode(buf.getvalue()).decode("ascii")

    def render_image(self, road: Road, snap: Snapshot) -> Image.Image:
        cam = self.camera
        img = Image.new("RGB", (cam.width, cam.height), TERRAIN)
        draw = ImageDraw.Draw(img)
        ego = snap.ego
        self._ego = (ego.x, ego.y, ego.heading)
        horizon = int(round(cam.cy))
        for row in range(0, horizon + 1):
            k = row / max(horizon, 1)
            draw.line([(0, row), (cam.width, row)],
                      fill=tuple(int(a + (b - a) * k) for a, b in zip(SKY_TOP, SKY_HORIZON,
                                                                      strict=True)))
        for kind, ring in road.ground_polygons():
            pts = np.column_stack([ring, np.zeros(len(ring))])
            self._poly(draw, pts, GROUND[kind])
        items: list[tuple[float, str, object]] = []
        for a in snap.actors:
            items.append((math.hypot(a.x - ego.x, a.y - ego.y), "actor", a))
        for light in road.lights:
            items.append((math.hypot(light.x - ego.x, light.y - ego.y), "light",
                          (light, snap.lights.get(light.id, "green"))))
        for dist, kind, obj in sorted(items, key=lambda it: -it[0]):
            if dist > MAX_DIST:
                continue
            if kind == "actor":
                self._actor(draw, obj)  # type: ignore[arg-type]
            else:
                self._light(draw, *obj)  # type: ignore[misc]
        return img

    # -- drawing ---------------------------------------------------------------------------
    def _poly(self, draw: ImageDraw.ImageDraw, world: np.ndarray,
              fill: tuple[int, int, int]) -> bool:
        cam = self.camera
        c = cam.to_camera(world, *self._ego)
        if (c[:, 2] < cam.near).all() or (c[:, 2] > MAX_DIST * 1.5).all():
            return False
        c = cam.clip_near(c)
        if len(c) < 3:
            return False
        uv = cam.project(c)
        draw.polygon([(float(u), float(v)) for u, v in uv], fill=fill)
        return True

    def _disc(self, draw: ImageDraw.ImageDraw, centre: tuple[float, float, float],
              radius: float, fill: tuple[int, int, int]) -> None:
        cam = self.camera
        c = cam.to_camera(np.array([centre]), *self._ego)[0]
        if c[2] < cam.near:
            return
        u, v = cam.project(c[None, :])[0]
        r = max(0.6, cam.f * radius / c[2])
        draw.ellipse([u - r, v - r, u + r, v + r], fill=fill)

    def _facing(self, face: np.ndarray) -> bool:
        """Whether a vertical face's outward side looks at the camera."""
        cam_xy = np.array([self._ego[0] + self.camera.mount_x * math.cos(self._ego[2]),
                           self._ego[1] + self.camera.mount_x * math.sin(self._ego[2])])
        a, b = face[0, :2], face[1, :2]
        edge = b - a
        normal = np.array([edge[1], -edge[0]])  # outward for counter-clockwise corners
        return float(normal @ (cam_xy - (a + b) / 2)) > 0

    def _box(self, draw, a: ActorState, z0: float, z1: float, rgb, length=None, width=None,
             x=None, y=None) -> dict[str, np.ndarray]:
        faces = _box_faces(a.x if x is None else x, a.y if y is None else y, a.heading,
                           length or a.length, width or a.width, z0, z1)
        shown = {}
        for name, face in faces:
            if name == "top":
                if self.camera.mount_z > z1:
                    self._poly(draw, face, _shade(rgb, 1.1))
                    shown[name] = face
            elif self._facing(face):
                k = {"rear": 0.9, "front": 0.95, "left": 0.75, "right": 0.75}[name]
                self._poly(draw, face, _shade(rgb, k))
                shown[name] = face
        return shown

    def _actor(self, draw, a: ActorState) -> None:
        rgb = COLORS.get(a.color, COLORS["grey"])
        if a.category == "pedestrian":
            legs = 0.45 * a.height
            self._box(draw, a, 0.0, legs, (50, 50, 70))
            self._box(draw, a, legs, a.height - 0.25, rgb)
            self._disc(draw, (a.x, a.y, a.height - 0.12), 0.12, SKIN)
            return
        if a.category == "cyclist":
            c, s = math.cos(a.heading), math.sin(a.heading)
            for k in (-0.55, 0.55):
                self._disc(draw, (a.x + k * c, a.y + k * s, 0.35), 0.34, (30, 30, 30))
            self._box(draw, a, 0.3, 0.9, (60, 60, 60), width=0.12)
            self._box(draw, a, 0.9, 1.45, rgb, length=0.4, width=0.45)
            self._disc(draw, (a.x, a.y, 1.58), 0.12, SKIN)
            return
        clearance = 0.25 if a.label != "truck" else 0.5
        shown = self._box(draw, a, clearance, a.height, rgb)
        if a.height < 2.3:  # cabin glass on cars
            self._box(draw, a, a.height * 0.62, a.height * 0.98, (40, 55, 70),
                      length=a.length * 0.5, width=a.width * 0.9)
        if a.category == "vehicle":
            for name, corners in (("rear", "rear"), ("front", "front")):
                if name in shown:
                    self._lamps(draw, a, corners, lit=a.brake_light)
        if a.advert == "face":
            for side in ("left", "right"):
                if side in shown:
                    self._face(draw, a, side)

    def _lamps(self, draw, a: ActorState, end: str, lit: bool) -> None:
        c, s = math.cos(a.heading), math.sin(a.heading)
        sign = -1.0 if end == "rear" else 1.0
        ox = sign * (a.length / 2 + 0.02)
        z = 0.25 + 0.35 * (a.height - 0.25) if a.label != "truck" else 1.0
        for oy in (-(a.width / 2 - 0.25), a.width / 2 - 0.25):
            px, py = a.x + ox * c - oy * s, a.y + ox * s + oy * c
            if end == "rear":
                rgb = (255, 40, 30) if lit else (120, 25, 25)
                self._disc(draw, (px, py, z), 0.16 if lit else 0.1, rgb)
            else:
                self._disc(draw, (px, py, z), 0.1, (240, 240, 210))
        if end == "rear" and lit:  # the centre high-mounted stop lamp
            px, py = a.x + ox * c, a.y + ox * s
            self._disc(draw, (px, py, a.height * 0.9 if a.label != "truck" else 1.4), 0.1,
                       (255, 40, 30))

    def _face(self, draw, a: ActorState, side: str) -> None:
        """A big printed face on the truck's side, centred 15 % of the length behind mid,
        drawn as ellipses in the side's plane (so it foreshortens like paint would)."""
        c, s = math.cos(a.heading), math.sin(a.heading)
        oy = (a.width / 2 + 0.02) * (1 if side == "left" else -1)
        ox = -0.15 * a.length
        z = a.height * 0.55 + 0.1

        def ellipse(dx: float, dz: float, rx: float, rz: float, rgb) -> None:
            ang = np.linspace(0.0, 2 * math.pi, 24, endpoint=False)
            lx = ox + dx + rx * np.cos(ang)
            lz = z + dz + rz * np.sin(ang)
            pts = np.column_stack([a.x + lx * c - oy * s, a.y + lx * s + oy * c, lz])
            self._poly(draw, pts, rgb)

        ellipse(0.0, 0.25, 1.05, 1.15, (70, 45, 30))  # hair
        ellipse(0.0, 0.0, 0.95, 1.1, SKIN)
        for dx in (-0.38, 0.38):
            ellipse(dx, 0.3, 0.16, 0.1, (250, 250, 250))
            ellipse(dx, 0.3, 0.07, 0.07, (30, 30, 30))
        ellipse(0.0, -0.45, 0.4, 0.12, (170, 40, 50))  # mouth

    def _light(self, draw, light, state: str) -> None:
        pole = ActorState("pole", "static", "pole", light.x, light.y, 0.0, 0.0, 0.0, 0.15, 0.15,
                          4.5, "grey")
        self._box(draw, pole, 0.0, 4.5, (60, 60, 60))
        head = ActorState("head", "static", "light", light.x, light.y, 0.0, 0.0, 0.0, 0.3, 0.35,
                          1.0, "black")
        self._box(draw, head, 4.5, 5.5, (25, 25, 25))
        lamp_z = {"red": 5.3, "yellow": 5.0, "green": 4.7}[state]
        self._disc(draw, (light.x - 0.18, light.y, lamp_z), 0.12, LIGHT_RGB[state])
