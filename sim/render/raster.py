"""Rasterise a world snapshot into the front-camera RGB frame (Pillow). Deterministic.

Painter's algorithm: sky and terrain, the road's ground paint (road, shoulder, sidewalks,
lane markings, crosswalks, stop line), then objects far to near as shaded 3-D boxes with
their details: brake lights on vehicles (bright when lit), heads on pedestrians, wheels on
bicycles, lamps on traffic lights, and the face printed on a truck (the paper's case b).

The `Environment` tones it all: night darkens everything but lamps (tail lights glow, lit
brake lights glow brighter, oncoming headlights shine, the ego's headlights light the road
ahead), rain and snow grey the sky and add streaks or flakes, snow whitens the verges, fog
fades colours towards grey with distance; urban scenes stand buildings behind the sidewalks.
Precipitation is drawn from a generator seeded by the camera's seed and the snapshot's time,
so a frame stays a function of (road, snapshot, environment, seed).
"""

from __future__ import annotations

import base64
import io
import math

import numpy as np
from PIL import Image, ImageDraw

from sim.world import COLORS, ActorState, Road, Snapshot

from .camera import PinholeCamera
from .environment import Environment

__all__ = ["BUILDING_COLORS", "FrontCamera"]

GROUND = {"road": (70, 70, 74), "shoulder": (92, 90, 88), "sidewalk": (160, 156, 148),
          "marking": (235, 235, 235), "marking_yellow": (225, 185, 40)}
SKY_TOP, SKY_HORIZON, TERRAIN = (96, 150, 215), (190, 215, 238), (96, 128, 72)
SKIN = (224, 182, 150)
LIGHT_RGB = {"green": (40, 230, 90), "yellow": (250, 200, 30), "red": (240, 40, 40)}
MAX_DIST = 150.0  # [m] nothing farther is drawn
SKY = {  # (top, horizon) by weather, day
    "sunny": (SKY_TOP, SKY_HORIZON), "rainy": ((105, 112, 122), (160, 165, 172)),
    "snowy": ((160, 166, 176), (212, 216, 222)), "foggy": ((178, 182, 188), (200, 203, 207)),
}
NIGHT_SKY = ((8, 10, 22), (28, 32, 48))
FOG_RGB = {"day": (196, 199, 203), "night": (40, 42, 48)}
URBAN_TERRAIN, SNOW_RGB = (118, 114, 108), (226, 229, 234)
BUILDING_COLORS = ((150, 120, 100), (175, 170, 160), (120, 110, 105), (190, 180, 150),
                   (105, 115, 125))
NIGHT_AMBIENT = 0.22  # share of daylight left on unlit surfaces at night
HEADLIGHT_RANGE = 45.0  # [m] the ego's low beams light the road this far
TAIL_RGB, HEADLAMP_RGB = (170, 20, 18), (255, 250, 225)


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
                 camera: PinholeCamera | None = None,
                 environment: Environment | None = None, seed: int = 0) -> None:
        """`seed`: of the precipitation pattern (with the frame's time), so two episodes'
        rain differs while one episode's frames stay reproducible."""
        self.camera = camera or PinholeCamera(width, height)
        self.env = environment or Environment()
        self.seed = seed
        self._dist = 0.0  # [m] distance of the item being drawn (for night and fog)
        self._buildings: dict[int, list[ActorState]] = {}
        self._fog_mask: Image.Image | None = None  # per-row fog opacity, made on first use
        self._fog_img: Image.Image | None = None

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

    def box_of(self, snap: Snapshot, a: ActorState) -> tuple[int, int, int, int] | None:
        """The actor's 2-D box in image pixels (x_min, y_min, x_max, y_max), from the same
        projection the frame is drawn with: its 3-D box's faces clipped at the near plane,
        then to the image. None when nothing of it is in front of the camera or in view."""
        cam, ego = self.camera, snap.ego
        pts = []
        for _, face in _box_faces(a.x, a.y, a.heading, a.length, a.width, 0.0, a.height):
            c = cam.clip_near(cam.to_camera(face, ego.x, ego.y, ego.heading))
            if len(c):
                pts.append(cam.project(c))
        if not pts:
            return None
        uv = np.concatenate(pts)
        x0, y0 = np.floor(uv.min(axis=0))
        x1, y1 = np.ceil(uv.max(axis=0))
        x0, x1 = max(0, int(x0)), min(cam.width - 1, int(x1))
        y0, y1 = max(0, int(y0)), min(cam.height - 1, int(y1))
        if x0 >= x1 or y0 >= y1:
            return None
        return x0, y0, x1, y1

    def render_image(self, road: Road, snap: Snapshot) -> Image.Image:
        cam, env = self.camera, self.env
        terrain = URBAN_TERRAIN if env.scene == "urban" else TERRAIN
        if env.weather == "snowy":
            terrain = SNOW_RGB
        img = Image.new("RGB", (cam.width, cam.height), self._ambient(terrain))
        draw = ImageDraw.Draw(img)
        ego = snap.ego
        self._ego = (ego.x, ego.y, ego.heading)
        self._dist = 0.0
        horizon = int(round(cam.cy))
        top, low = NIGHT_SKY if env.night else SKY[env.weather]
        for row in range(0, horizon + 1):
            k = row / max(horizon, 1)
            draw.line([(0, row), (cam.width, row)],
                      fill=tuple(int(a + (b - a) * k) for a, b in zip(top, low, strict=True)))
        ground = road.ground_polygons()
        for kind, ring in ground:
            if kind.startswith("marking"):
                continue
            pts = np.column_stack([ring, np.zeros(len(ring))])
            self._poly(draw, pts, self._ambient(self._ground_rgb(kind)))
        if env.night:
            self._poly(draw, self._headlight_patch(road, ego), _shade(GROUND["road"], 0.75))
        for kind, ring in ground:
            if kind.startswith("marking"):
                pts = np.column_stack([ring, np.zeros(len(ring))])
                self._poly(draw, pts, self._ambient(GROUND[kind], lit=0.6))
        if env.visibility < MAX_DIST * 10:
            img = self._fog_ground(img)
            draw = ImageDraw.Draw(img)
        items: list[tuple[float, str, object]] = []
        for a in snap.actors:
            items.append((math.hypot(a.x - ego.x, a.y - ego.y), "actor", a))
        for b in self._scenery(road):
            items.append((math.hypot(b.x - ego.x, b.y - ego.y), "building", b))
        for light in road.lights:
            items.append((math.hypot(light.x - ego.x, light.y - ego.y), "light",
                          (light, snap.lights.get(light.id, "green"))))
        for dist, kind, obj in sorted(items, key=lambda it: -it[0]):
            if dist > MAX_DIST:
                continue
            self._dist = dist
            if kind == "actor":
                self._actor(draw, obj)  # type: ignore[arg-type]
            elif kind == "building":
                self._box(draw, obj, 0.0, obj.height,  # type: ignore[attr-defined]
                          BUILDING_COLORS[int(obj.id.rsplit("-", 1)[1]) % 5])  # type: ignore
            else:
                self._light(draw, *obj)  # type: ignore[misc]
        self._precipitation(draw, snap.t)
        return img

    # -- environment -----------------------------------------------------------------------
    def _ground_rgb(self, kind: str) -> tuple[int, int, int]:
        rgb = GROUND[kind]
        if self.env.weather == "snowy" and kind in ("sidewalk", "shoulder"):
            return SNOW_RGB
        if self.env.weather == "rainy" and kind == "road":
            return _shade(rgb, 0.8)  # wet asphalt
        return rgb

    def _ambient(self, rgb, lit: float = 0.0) -> tuple[int, int, int]:
        """A surface colour under the scene's light (night: ambient plus `lit` of daylight)."""
        if not self.env.night:
            return rgb
        return _shade(rgb, NIGHT_AMBIENT + lit * (1 - NIGHT_AMBIENT))

    def _tone(self, rgb, emissive: bool = False) -> tuple[int, int, int]:
        """An object's colour at `self._dist`: night light (the ego's headlights reach
        near objects) and fog. Lamps (`emissive`) keep their light and fade half as fast."""
        env, d = self.env, self._dist
        if env.night and not emissive:
            lit = 0.8 * math.exp(-d / (HEADLIGHT_RANGE / 2))
            rgb = _shade(rgb, NIGHT_AMBIENT + lit * (1 - NIGHT_AMBIENT))
        if env.visibility < MAX_DIST * 10:
            a = 1.0 - math.exp(-d / (env.visibility * (2.0 if emissive else 1.0)))
            fog = FOG_RGB[env.light]
            rgb = tuple(int(round(c + (f - c) * a)) for c, f in zip(rgb, fog, strict=True))
        return rgb  # type: ignore[return-value]

    def _headlight_patch(self, road: Road, ego) -> np.ndarray:
        """(n, 3) world polygon of the road lit by the ego's low beams (a widening wedge)."""
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        pts = []
        for fwd, half in ((2.5, 1.2), (HEADLIGHT_RANGE, 6.0)):
            for side in (-1.0, 1.0):
                lat = side * half
                pts.append((ego.x + fwd * c - lat * s, ego.y + fwd * s + lat * c))
        ring = [pts[0], pts[2], pts[3], pts[1]]
        return np.array([[x, min(max(y, road.y_right_edge), road.y_left_edge), 0.0]
                         for x, y in ring])

    def _fog_ground(self, img: Image.Image) -> Image.Image:
        """Fade sky and ground rows towards the fog colour by the ground distance of the row."""
        cam = self.camera
        if self._fog_mask is None or self._fog_img is None:
            rows = np.arange(cam.height, dtype=np.float64) + 0.5
            below = np.maximum(rows - cam.cy, 1e-3)
            dist = np.where(rows > cam.cy, cam.f * cam.mount_z / below, np.inf)
            alpha = 1.0 - np.exp(-dist / self.env.visibility)  # (H,)
            column = np.round(alpha * 255).astype(np.uint8)[:, None]
            self._fog_mask = Image.fromarray(np.repeat(column, cam.width, axis=1), mode="L")
            self._fog_img = Image.new("RGB", (cam.width, cam.height), FOG_RGB[self.env.light])
        return Image.composite(self._fog_img, img, self._fog_mask)

    def _scenery(self, road: Road) -> list[ActorState]:
        """Urban scenes: buildings behind both sidewalks, a fixed pattern per road."""
        if self.env.scene != "urban":
            return []
        key = id(road)
        if key not in self._buildings:
            out: list[ActorState] = []
            j = road.intersection
            right = road.y_right_curb - road.sidewalk_width - 6.0
            left = road.y_left_edge + road.sidewalk_width + 6.0
            for i, x in enumerate(np.arange(road.x_min, road.x_max, 16.0)):
                if j is not None and abs(x - j.x) < j.half_width + road.sidewalk_width + 8.0:
                    continue
                for side, y in ((0, right), (1, left)):
                    k = (i * 7 + side * 3) % 5
                    out.append(ActorState(f"building-{2 * i + side}", "static", "building",
                                          float(x), y, 0.0, 0.0, 0.0, 13.0, 10.0,
                                          7.0 + 2.5 * k, "grey"))
            self._buildings[key] = out
        return self._buildings[key]

    def _precipitation(self, draw: ImageDraw.ImageDraw, t: float) -> None:
        """Rain streaks or snow flakes, from a generator seeded by the frame's time."""
        weather = self.env.weather
        if weather not in ("rainy", "snowy"):
            return
        cam = self.camera
        rng = np.random.default_rng((self.seed % (2 ** 32), int(round(t * 1000)) % (2 ** 32)))
        n = int(cam.width * cam.height / (900 if weather == "rainy" else 1400))
        xs = rng.uniform(0, cam.width, n)
        ys = rng.uniform(0, cam.height, n)
        scale = cam.width / 384
        if weather == "rainy":
            rgb = (150, 155, 165) if not self.env.night else (70, 72, 80)
            for x, y in zip(xs.tolist(), ys.tolist(), strict=True):
                draw.line([(x, y), (x - 1.5 * scale, y + 7 * scale)], fill=rgb)
        else:
            rgb = (245, 245, 250) if not self.env.night else (150, 150, 160)
            r = max(0.5, 0.9 * scale)
            for x, y in zip(xs.tolist(), ys.tolist(), strict=True):
                draw.ellipse([x - r, y - r, x + r, y + r], fill=rgb)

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
              radius: float, fill: tuple[int, int, int], emissive: bool = False) -> None:
        cam = self.camera
        c = cam.to_camera(np.array([centre]), *self._ego)[0]
        if c[2] < cam.near:
            return
        u, v = cam.project(c[None, :])[0]
        r = max(0.6, cam.f * radius / c[2])
        draw.ellipse([u - r, v - r, u + r, v + r], fill=self._tone(fill, emissive))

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
                    self._poly(draw, face, self._tone(_shade(rgb, 1.1)))
                    shown[name] = face
            elif self._facing(face):
                k = {"rear": 0.9, "front": 0.95, "left": 0.75, "right": 0.75}[name]
                self._poly(draw, face, self._tone(_shade(rgb, k)))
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
        if a.advert in ("face", "poster"):
            for side in ("left", "right"):
                if side in shown:
                    (self._face if a.advert == "face" else self._poster)(draw, a, side)

    def _lamps(self, draw, a: ActorState, end: str, lit: bool) -> None:
        """Rear: brake lights (bright when lit; tail lights glow at night). Front: headlamps
        (shining at night)."""
        c, s = math.cos(a.heading), math.sin(a.heading)
        sign = -1.0 if end == "rear" else 1.0
        ox = sign * (a.length / 2 + 0.02)
        z = 0.25 + 0.35 * (a.height - 0.25) if a.label != "truck" else 1.0
        night = self.env.night
        for oy in (-(a.width / 2 - 0.25), a.width / 2 - 0.25):
            px, py = a.x + ox * c - oy * s, a.y + ox * s + oy * c
            if end == "rear" and lit:
                self._disc(draw, (px, py, z), 0.2 if night else 0.16, (255, 40, 30),
                           emissive=True)
            elif end == "rear":
                if night:
                    self._disc(draw, (px, py, z), 0.1, TAIL_RGB, emissive=True)
                else:
                    self._disc(draw, (px, py, z), 0.1, (120, 25, 25))
            elif night:
                self._disc(draw, (px, py, z), 0.16, HEADLAMP_RGB, emissive=True)
            else:
                self._disc(draw, (px, py, z), 0.1, (240, 240, 210))
        if end == "rear" and lit:  # the centre high-mounted stop lamp
            px, py = a.x + ox * c, a.y + ox * s
            self._disc(draw, (px, py, a.height * 0.9 if a.label != "truck" else 1.4), 0.1,
                       (255, 40, 30), emissive=True)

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
            self._poly(draw, pts, self._tone(rgb))

        ellipse(0.0, 0.25, 1.05, 1.15, (70, 45, 30))  # hair
        ellipse(0.0, 0.0, 0.95, 1.1, SKIN)
        for dx in (-0.38, 0.38):
            ellipse(dx, 0.3, 0.16, 0.1, (250, 250, 250))
            ellipse(dx, 0.3, 0.07, 0.07, (30, 30, 30))
        ellipse(0.0, -0.45, 0.4, 0.12, (170, 40, 50))  # mouth

    def _poster(self, draw, a: ActorState, side: str) -> None:
        """A life-size person printed on a bus's side (an advert): head, torso, legs, drawn
        in the side's plane like `_face`."""
        c, s = math.cos(a.heading), math.sin(a.heading)
        oy = (a.width / 2 + 0.02) * (1 if side == "left" else -1)
        ox = 0.2 * a.length

        def quad(dx0: float, dx1: float, z0: float, z1: float, rgb) -> None:
            lx = np.array([ox + dx0, ox + dx1, ox + dx1, ox + dx0])
            lz = np.array([z0, z0, z1, z1])
            pts = np.column_stack([a.x + lx * c - oy * s, a.y + lx * s + oy * c, lz])
            self._poly(draw, pts, self._tone(rgb))

        quad(-0.7, 0.7, 0.45, 2.4, (245, 240, 225))  # the poster's backdrop
        quad(-0.28, -0.05, 0.55, 1.35, (40, 45, 70))  # legs
        quad(0.05, 0.28, 0.55, 1.35, (40, 45, 70))
        quad(-0.32, 0.32, 1.35, 1.95, (170, 40, 40))  # torso
        quad(-0.14, 0.14, 1.97, 2.28, SKIN)  # head

    def _light(self, draw, light, state: str) -> None:
        pole = ActorState("pole", "static", "pole", light.x, light.y, 0.0, 0.0, 0.0, 0.15, 0.15,
                          4.5, "grey")
        self._box(draw, pole, 0.0, 4.5, (60, 60, 60))
        head = ActorState("head", "static", "light", light.x, light.y, 0.0, 0.0, 0.0, 0.3, 0.35,
                          1.0, "black")
        self._box(draw, head, 4.5, 5.5, (25, 25, 25))
        lamp_z = {"red": 5.3, "yellow": 5.0, "green": 4.7}[state]
        self._disc(draw, (light.x - 0.18, light.y, lamp_z), 0.12, LIGHT_RGB[state],
                   emissive=True)
