"""Synthetic Bench2Drive and MM-AU fixtures, laid out like the real datasets.

Nothing here is copied from either dataset: the files are generated with the real names,
keys, value types, compression and image sizes (REFERENCE section 7), holding scenes the
tests choose. Images are flat grey with the objects' boxes filled in distinct colours, so a
test can check where a converter put a box.

Bench2Drive: the ego drives straight along its heading at `ego_speed` from a non-trivial
world pose (CARLA world, left-handed: y to the right); objects are given in the ego frame of
frame 0 (right-handed: x forward, y LEFT) and move at fixed world velocities. The fixture
draws an object's box by a pinhole projection in the ego frame (camera at x 0.80, z 1.60 m,
fx = fy = 1142.5, 1600 x 900), independently of the `world2cam` matrix it writes.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

B2D_SIZE = (1600, 900)
FOCAL = 1142.5  # fov 70 deg at 1600 px
CAM_X, CAM_Z = 0.80, 1.60  # [m] CAM_FRONT in the ego frame
BACKGROUND = (90, 90, 90)
EGO_WORLD = (120.0, -45.0, 0.0)  # CARLA world position of the ego at frame 0
EGO_YAW = 30.0  # [deg] CARLA yaw (clockwise seen from above)
EGO_EXTENT = (2.45, 1.05, 0.75)
CAP_SIZE = (1280, 720)  # MM-AU CAP-DATA frames (JPEG)
DADA_SIZE = (1584, 660)  # DADA-2000 frames (PNG)
CLEAR_NOON = {"cloudiness": 5.0, "precipitation": 0.0, "precipitation_deposits": 0.0,
              "wind_intensity": 10.0, "sun_azimuth_angle": -1.0, "sun_altitude_angle": 45.0,
              "fog_density": 2.0, "fog_distance": 0.75, "fog_falloff": 0.1, "wetness": 0.0,
              "scattering_intensity": 1.0, "mie_scattering_scale": 0.03,
              "rayleigh_scattering_scale": 0.0331, "dust_storm": 0.0}


@dataclass
class B2DObject:
    """An actor, placed in the ego frame of frame 0 (right-handed: y is LEFT)."""

    id: int
    x: float
    y: float
    cls: str = "vehicle"  # vehicle, walker, traffic_light
    yaw: float = 0.0  # [deg] counter-clockwise from the ego's heading
    vx: float = 0.0  # [m/s] world velocity, in the axes of the ego frame of frame 0
    vy: float = 0.0
    extent: tuple[float, float, float] = (2.2, 0.9, 0.75)
    color: str = "20,20,20"
    base_type: str = "car"
    light_state: str = "NONE"
    state: str = "dynamic"
    draw: tuple[int, int, int] | None = None  # fill its box with this colour


@dataclass
class B2DClip:
    name: str = "ParkingCutIn_Town12_Route1_Weather3"
    frames: int = 60
    ego_speed: float = 0.0  # [m/s]
    brake: dict[int, float] = field(default_factory=dict)  # frame -> brake (else 0.0)
    objects: list[B2DObject] = field(default_factory=list)
    weather: dict[str, float] = field(default_factory=lambda: dict(CLEAR_NOON))
    command_near: int = 4  # LANEFOLLOW


def _ue_rotation(yaw_deg: float) -> np.ndarray:
    """carla.Transform's rotation matrix for a yaw (pitch = roll = 0)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _transform(location: np.ndarray, yaw_deg: float) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = _ue_rotation(yaw_deg)
    matrix[:3, 3] = location
    return matrix


def _ego_origin(clip: B2DClip, k: int) -> np.ndarray:
    return np.array(EGO_WORLD) + _ue_rotation(EGO_YAW) @ np.array(
        [clip.ego_speed * k / 10.0, 0.0, 0.0])


def _to_world(clip: B2DClip, local_rh: np.ndarray) -> np.ndarray:
    """Points in the ego frame of frame 0 (right-handed) -> CARLA world (left-handed)."""
    raw = local_rh * np.array([1.0, -1.0, 1.0])
    return raw @ _ue_rotation(EGO_YAW).T + np.array(EGO_WORLD)


def _corners_rh(obj: B2DObject, centre: np.ndarray) -> np.ndarray:
    ex, ey, ez = obj.extent
    c, s = math.cos(math.radians(obj.yaw)), math.sin(math.radians(obj.yaw))
    out = []
    for sx in (1, -1):
        for sy in (1, -1):
            for sz in (1, -1):
                lx, ly = sx * ex, sy * ey
                out.append([centre[0] + c * lx - s * ly, centre[1] + s * lx + c * ly,
                            centre[2] + sz * ez])
    return np.array(out)


def pinhole_box(corners_ego: np.ndarray) -> tuple[int, int, int, int] | None:
    """The fixture's own projection: ego-frame corners (right-handed) -> clipped pixel box."""
    fwd = corners_ego[:, 0] - CAM_X
    if (fwd <= 0.1).any():
        return None
    u = B2D_SIZE[0] / 2 + FOCAL * (-corners_ego[:, 1]) / fwd
    v = B2D_SIZE[1] / 2 - FOCAL * (corners_ego[:, 2] - CAM_Z) / fwd
    x0, x1 = max(0, math.floor(u.min())), min(B2D_SIZE[0] - 1, math.ceil(u.max()))
    y0, y1 = max(0, math.floor(v.min())), min(B2D_SIZE[1] - 1, math.ceil(v.max()))
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def _jpeg(size: tuple[int, int], boxes: list[tuple[tuple[int, int, int, int],
                                                   tuple[int, int, int]]]) -> bytes:
    image = Image.new("RGB", size, BACKGROUND)
    draw = ImageDraw.Draw(image)
    for box, colour in boxes:
        draw.rectangle(box, fill=colour)
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=90)
    return buffer.getvalue()


def _box_entry(clip: B2DClip, obj: B2DObject, centre_rh: np.ndarray, ego_k: np.ndarray,
               speed: float) -> dict:
    world_centre = _to_world(clip, centre_rh[None, :])[0]
    corners = _to_world(clip, _corners_rh(obj, centre_rh))
    yaw_raw = EGO_YAW - obj.yaw
    entry = {
        "class": obj.cls, "id": obj.id,
        "location": [float(world_centre[0]), float(world_centre[1]),
                     float(world_centre[2] - obj.extent[2])],
        "rotation": [0.0, 0.0, yaw_raw], "extent": list(obj.extent),
        "center": [float(v) for v in world_centre],
        "world_cord": [[float(v) for v in c] for c in corners],
        "distance": float(np.linalg.norm(world_centre[:2] - ego_k[:2])),
        "speed": speed, "semantic_tags": [14], "type_id": f"{obj.cls}.fixture",
    }
    if obj.cls == "vehicle":
        entry.update(state=obj.state, color=obj.color, base_type=obj.base_type,
                     light_state=obj.light_state, brake=0.0, num_points=120)
    elif obj.cls == "walker":
        entry.update(gender="female", age="adult", num_points=40, speed=0.0)
    else:
        entry.update(state=0, affects_ego=False)
    return entry


def write_b2d_clip(root: Path, clip: B2DClip) -> Path:
    """One clip folder `root/<name>/` with anno/NNNNN.json.gz and camera/rgb_front/NNNNN.jpg."""
    folder = root / clip.name
    (folder / "anno").mkdir(parents=True)
    (folder / "camera" / "rgb_front").mkdir(parents=True)
    intrinsic = [[FOCAL, 0.0, 800.0], [0.0, FOCAL, 450.0], [0.0, 0.0, 1.0]]
    images: dict[tuple, bytes] = {}
    for k in range(clip.frames):
        t = k / 10.0
        ego_k = _ego_origin(clip, k)
        ego_shift = np.array([clip.ego_speed * t, 0.0, 0.0])  # ego-frame-0 axes
        cam = ego_k + _ue_rotation(EGO_YAW) @ np.array([CAM_X, 0.0, CAM_Z])
        world2cam = np.linalg.inv(_transform(cam, EGO_YAW))
        ego_corners = _to_world(clip, _corners_rh(
            B2DObject(0, 0, 0, extent=EGO_EXTENT), ego_shift + np.array([0, 0, 0.75])))
        boxes = [{"class": "ego_vehicle", "id": 1, "type_id": "vehicle.lincoln.mkz_2020",
                  "base_type": "car", "location": [float(v) for v in ego_k],
                  "rotation": [0.0, 0.0, EGO_YAW], "extent": list(EGO_EXTENT),
                  "center": [float(ego_k[0]), float(ego_k[1]), 0.75],
                  "world_cord": [[float(v) for v in c] for c in ego_corners],
                  "color": "0,0,0", "speed": clip.ego_speed, "brake": 0.0,
                  "world2ego": np.linalg.inv(_transform(ego_k, EGO_YAW)).tolist()}]
        drawn = []
        for obj in clip.objects:
            centre = np.array([obj.x + obj.vx * t, obj.y + obj.vy * t, obj.extent[2]])
            speed = math.hypot(obj.vx, obj.vy)
            boxes.append(_box_entry(clip, obj, centre, ego_k, speed))
            if obj.draw is not None:
                rel = _corners_rh(obj, centre) - ego_shift
                box = pinhole_box(rel)
                if box is not None:
                    drawn.append((float(np.hypot(*(centre[:2] - ego_shift[:2]))), box,
                                  obj.draw))
        drawn.sort(key=lambda d: -d[0])  # far first: nearer objects cover farther ones
        key = tuple((b, c) for _, b, c in drawn)
        if key not in images:
            images[key] = _jpeg(B2D_SIZE, [(b, c) for _, b, c in drawn])
        (folder / "camera" / "rgb_front" / f"{k:05d}.jpg").write_bytes(images[key])
        brake = clip.brake.get(k, 0.0)
        anno = {
            "x": float(ego_k[0]), "y": float(ego_k[1]),
            "theta": math.pi / 2 + math.radians(EGO_YAW), "speed": clip.ego_speed,
            "throttle": 0.0 if brake > 0 else 0.5, "brake": brake, "steer": 0.0,
            "reverse": False, "should_brake": int(brake > 0.5), "only_ap_brake": False,
            "command_near": clip.command_near, "command_far": 4,
            "x_command_near": float(ego_k[0]) + 10.0, "y_command_near": float(ego_k[1]),
            "x_command_far": float(ego_k[0]) + 40.0, "y_command_far": float(ego_k[1]),
            "x_target": float(ego_k[0]) + 5.0, "y_target": float(ego_k[1]),
            "next_command": 4, "weather": clip.weather,
            "acceleration": [0.0, 0.0, 9.81], "angular_velocity": [0.0, 0.0, 0.0],
            "bounding_boxes": boxes,
            "sensors": {"CAM_FRONT": {
                "location": [float(v) for v in cam], "rotation": [0.0, 0.0, EGO_YAW],
                "intrinsic": intrinsic, "world2cam": world2cam.tolist(),
                "cam2ego": _transform(np.array([CAM_X, 0.0, CAM_Z]), 0.0).tolist(),
                "fov": 70, "image_size_x": B2D_SIZE[0], "image_size_y": B2D_SIZE[1]}},
        }
        with gzip.open(folder / "anno" / f"{k:05d}.json.gz", "wt", encoding="utf-8") as f:
            json.dump(anno, f)
    return folder


# ------------------------------------------------------------------------------- MM-AU


@dataclass
class MMVideo:
    dataset: str  # CAP-DATA or DADA-DATA
    type: str
    name: str
    total: int = 60
    t_ai: int = 30
    t_co: int = 50
    accident: str = "1"
    weather: str = "1"
    light: str = "1"
    scenes: str = "4"
    linear: str = "1"
    group: str = "11-20"  # CAP-DATA only
    boxes: dict[int, list[tuple[str, list[float]]]] = field(default_factory=dict)

    @property
    def folder(self) -> Path:
        if self.dataset == "CAP-DATA":
            return Path("CAP-DATA") / self.group / self.type / self.name
        return Path("DADA-DATA") / self.type / self.name

    def frame_file(self, n: int) -> str:
        return f"{n:06d}.jpg" if self.dataset == "CAP-DATA" else f"{n:04d}.png"

    def record(self) -> dict[str, str]:
        return {"video_name": self.name, "type": self.type, "weather": self.weather,
                "light": self.light, "scenes": self.scenes, "linear": self.linear,
                "accident occurred": self.accident,
                "abnormal_start_frame": str(self.t_ai), "abnormal_end_frame": str(self.t_co + 5),
                "accident_frame": str(self.t_co), "total_frames": str(self.total),
                "t_ai": str(self.t_ai), "t_co": str(self.t_co), "t_ae": str(self.t_co + 5),
                "texts": "a car suddenly turns in front of the ego vehicle",
                "causes": "the car did not yield", "measures": "slow down at junctions"}


COCO_CATEGORIES = [{"id": i, "name": n} for i, n in enumerate(
    ("motorcycle", "truck", "bus", "traffic light", "person", "bicycle", "car"), 1)]
_CATEGORY_ID = {c["name"]: c["id"] for c in COCO_CATEGORIES}


def _coco(entries: list[tuple[str, tuple[int, int], list[tuple[str, list[float]]]]]) -> dict:
    images, annotations = [], []
    for image_id, (file_name, (w, h), boxes) in enumerate(entries, 1):
        images.append({"id": image_id, "file_name": file_name, "width": w, "height": h})
        for cls, bbox in boxes:
            annotations.append({"id": len(annotations) + 1, "image_id": image_id,
                                "category_id": _CATEGORY_ID[cls], "bbox": bbox,
                                "area": bbox[2] * bbox[3], "iscrowd": 0, "score": 0.9})
    return {"images": images, "categories": COCO_CATEGORIES, "annotations": annotations}


_FLAT: dict[str, bytes] = {}


def _flat_frame(dataset: str) -> bytes:
    """A flat frame of the tree's size and format (encoded once)."""
    if dataset not in _FLAT:
        size = CAP_SIZE if dataset == "CAP-DATA" else DADA_SIZE
        buffer = io.BytesIO()
        Image.new("RGB", size, BACKGROUND).save(buffer, "JPEG" if dataset == "CAP-DATA"
                                                 else "PNG")
        _FLAT[dataset] = buffer.getvalue()
    return _FLAT[dataset]


def write_mm_au(root: Path, videos: list[MMVideo], container: str = "json",
                detections: str = "per-video") -> Path:
    """An MM-AU root: frames, a metadata file (`json` keyed by video, `list` JSON array, or
    `csv`), and COCO detections (`per-video` files or one `global` file)."""
    root.mkdir(parents=True, exist_ok=True)
    global_entries = []
    for video in videos:
        images = root / video.folder / "images"
        images.mkdir(parents=True)
        size = CAP_SIZE if video.dataset == "CAP-DATA" else DADA_SIZE
        frame = _flat_frame(video.dataset)
        for n in range(1, video.total + 1):
            (images / video.frame_file(n)).write_bytes(frame)
        entries = [(video.frame_file(n), size, video.boxes.get(n, []))
                   for n in range(1, video.total + 1)]
        if detections == "per-video":
            (root / video.folder / "detections.json").write_text(json.dumps(_coco(entries)))
        else:
            global_entries += [(f"{video.type}_{video.name}_{name}", s, b)
                               for name, s, b in entries]
    if detections == "global":
        (root / "mm_au_frame_data.json").write_text(json.dumps(_coco(global_entries)))
    records = [v.record() for v in videos]
    if container == "csv":
        with (root / "mm-au_metadata.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(records[0]))
            writer.writeheader()
            writer.writerows(records)
    elif container == "list":
        (root / "mm-au_metadata.json").write_text(json.dumps(records))
    else:
        (root / "mm-au_metadata.json").write_text(json.dumps(
            {f"{v.type}/{v.name}": r for v, r in zip(videos, records, strict=True)}))
    return root
