"""Perception from ground truth, made deliberately imperfect.

What it gets wrong, on purpose (each is a blind spot the AEB is there for):

- latency: it reports the world as it was `latency_s` ago (the runner passes that snapshot);
- range: nothing beyond `range_m` ahead (VAD's BEV reaches 30 m, UniAD's 51.2 m);
- line of sight: a target whose rays from the front bumper are mostly blocked by vehicles or
  static objects is not detected (the child behind parked cars, the pedestrian behind the
  car in the left lane);
- misses and confirmation: each object is detected with a probability per frame, and a
  track is published only after `min_hits` consecutive detections;
- noise on position, speed and heading;
- false positives: a face printed on a truck, or a person on a bus poster, is detected as a
  pedestrian stepping out.

The random generator is passed in, so a seed reproduces a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from pydantic import BaseModel, ConfigDict, Field

from sim.world import ActorState, Snapshot

__all__ = ["PHANTOM_ADVERTS", "Detection", "Perception", "PerceptionConfig"]

# printed people a detector takes for pedestrians: a face on a truck, a person on a bus poster
PHANTOM_ADVERTS = frozenset({"face", "poster"})
ADVERT_OFFSET = {"face": -0.15, "poster": 0.2}  # where along the side it is printed (x length)


class PerceptionConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    latency_s: float = Field(0.2, ge=0, description="[s] capture to output")
    range_m: float = Field(40.0, gt=0, description="[m] ahead; between VAD 30 m and UniAD 51 m")
    rear_range_m: float = Field(10.0, ge=0, description="[m] behind the ego's centre")
    side_range_m: float = Field(15.0, gt=0, description="[m] to either side")
    p_detect_vehicle: float = Field(0.98, ge=0, le=1, description="per frame, visible")
    p_detect_vru: float = Field(0.9, ge=0, le=1, description="per frame, visible")
    min_hits: int = Field(2, ge=1, description="consecutive detections before a track is out")
    max_misses: int = Field(2, ge=0, description="frames a track coasts without a detection")
    min_visible_fraction: float = Field(0.4, gt=0, le=1,
                                        description="share of the 5 rays (corners, centre) "
                                        "that must be free")
    pos_noise_m: float = Field(0.08, ge=0, description="[m] position sigma at 0 m")
    pos_noise_per_m: float = Field(0.004, ge=0, description="[m/m] sigma growth with range")
    speed_noise: float = Field(0.25, ge=0, description="[m/s] sigma")
    heading_noise: float = Field(0.02, ge=0, description="[rad] sigma (moving objects)")
    fp_probability: float = Field(0.9, ge=0, le=1,
                                  description="per frame: a visible printed face is detected "
                                  "as a pedestrian")
    fp_lateral_speed: float = Field(1.3, ge=0,
                                    description="[m/s] the phantom seems to step towards the ego")
    fp_fov_deg: float = Field(60.0, gt=0, description="[deg] half field of view of the camera "
                              "that produces the phantom")


@dataclass(frozen=True)
class Detection:
    id: str
    category: str
    label: str
    x: float  # [m] world frame, at capture time
    y: float
    heading: float
    speed: float
    length: float
    width: float
    color: str
    t_capture: float
    false_positive: bool = False


@dataclass
class _Track:
    hits: int = 0
    misses: int = 0
    last: Detection | None = None


class Perception:
    def __init__(self, config: PerceptionConfig | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.config = config or PerceptionConfig()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._tracks: dict[str, _Track] = {}

    # --- ground truth -> raw detections ---------------------------------------------------
    def visible_mask(self, snap: Snapshot, actors: list[ActorState]) -> np.ndarray:
        """(n_actors,) bool: in range and in line of sight from the ego's front bumper."""
        cfg, ego = self.config, snap.ego
        if not actors:
            return np.zeros(0, dtype=bool)
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        rel = np.array([[a.x - ego.x, a.y - ego.y] for a in actors])  # (n, 2)
        lon = rel[:, 0] * c + rel[:, 1] * s
        lat = -rel[:, 0] * s + rel[:, 1] * c
        in_range = ((lon < cfg.range_m) & (lon > -cfg.rear_range_m)
                    & (np.abs(lat) < cfg.side_range_m))
        occluder_idcs = [i for i, a in enumerate(actors) if a.occludes]
        if not occluder_idcs or not in_range.any():
            return in_range
        occluders = shapely.polygons([actors[i].corners() for i in occluder_idcs])
        tree = shapely.STRtree(occluders)
        sensor = np.array(ego.front)
        target_idcs = np.flatnonzero(in_range)
        ends = np.concatenate([np.vstack([actors[i].corners(), [[actors[i].x, actors[i].y]]])
                               for i in target_idcs])  # (n_targets * 5, 2)
        rays = shapely.linestrings(np.stack([np.broadcast_to(sensor, ends.shape), ends], 1))
        ray_idcs, occ_idcs = tree.query(rays, predicate="intersects")  # pairs
        ray_target = target_idcs[ray_idcs // 5]
        blocker = np.asarray(occluder_idcs)[occ_idcs]
        blocked = np.zeros(len(ends), dtype=bool)
        blocked[ray_idcs[blocker != ray_target]] = True
        free_frac = 1.0 - blocked.reshape(-1, 5).mean(axis=1)
        visible = in_range.copy()
        visible[target_idcs] = free_frac >= cfg.min_visible_fraction
        return visible

    def _noisy(self, a: ActorState, ego_xy: tuple[float, float], t: float) -> Detection:
        cfg, rng = self.config, self.rng
        dist = math.hypot(a.x - ego_xy[0], a.y - ego_xy[1])
        sigma = cfg.pos_noise_m + cfg.pos_noise_per_m * dist
        dx, dy = rng.normal(0.0, sigma, 2)
        speed = max(0.0, a.speed + rng.normal(0.0, cfg.speed_noise)) if a.speed > 0.05 else 0.0
        heading = a.heading + (rng.normal(0.0, cfg.heading_noise) if a.speed > 0.05 else 0.0)
        return Detection(a.id, a.category, a.label, a.x + dx, a.y + dy, heading, speed,
                         a.length, a.width, a.color, t)

    def _phantom(self, truck: ActorState, snap: Snapshot) -> Detection | None:
        """The pedestrian a detector sees in the face printed on the truck's ego-facing side."""
        cfg, ego = self.config, snap.ego
        side = 1.0 if truck.y > ego.y else -1.0  # truck on the ego's left: its right side shows
        x = truck.x + ADVERT_OFFSET[truck.advert or "face"] * truck.length
        y = truck.y - side * (truck.width / 2 + 0.3)
        bearing = math.atan2(y - ego.y, x - ego.x) - ego.heading
        if x - ego.x < 2.0 or abs(bearing) > math.radians(cfg.fp_fov_deg):
            return None
        vx, vy = truck.velocity
        vy -= side * cfg.fp_lateral_speed
        dx, dy = self.rng.normal(0.0, cfg.pos_noise_m, 2)
        return Detection(f"fp-{truck.id}", "pedestrian", "adult", x + dx, y + dy,
                         math.atan2(vy, vx), math.hypot(vx, vy), 0.6, 0.6, "grey", snap.t,
                         false_positive=True)

    # --- raw detections -> confirmed tracks --------------------------------------------------
    def observe(self, snap: Snapshot) -> list[Detection]:
        """Confirmed detections for the world `snap` (captured `latency_s` before now)."""
        cfg = self.config
        actors = list(snap.actors)
        visible = self.visible_mask(snap, actors)
        raw: dict[str, Detection] = {}
        ego_xy = (snap.ego.x, snap.ego.y)
        for a, vis in zip(actors, visible, strict=True):
            if not vis:
                continue
            p = cfg.p_detect_vehicle if a.category in ("vehicle", "static") else cfg.p_detect_vru
            if self.rng.random() < p:
                raw[a.id] = self._noisy(a, ego_xy, snap.t)
            if a.advert in PHANTOM_ADVERTS and self.rng.random() < cfg.fp_probability:
                ph = self._phantom(a, snap)
                if ph is not None:
                    raw[ph.id] = ph
        out: list[Detection] = []
        for tid in set(self._tracks) | set(raw):
            tr = self._tracks.setdefault(tid, _Track())
            if tid in raw:
                tr.hits, tr.misses, tr.last = tr.hits + 1, 0, raw[tid]
            else:
                tr.misses += 1
                if tr.misses > cfg.max_misses:
                    del self._tracks[tid]
                    continue
            if tr.hits >= cfg.min_hits and tr.last is not None:
                out.append(tr.last)
        out.sort(key=lambda d: d.id)
        return out
