"""MM-AU videos to training samples (`dual-aeb data convert mm-au SRC --out DIR`).

Input (REFERENCE section 7), under SRC:
- frames `CAP-DATA/<group>/<type>/<video>/images/000001.jpg` (6 digits from 1) and
  `DADA-DATA/<type>/<video>/images/0001.png` (4 digits from 1);
- per-video metadata, every value a string (`video_name`, `type`, `weather` 1-4, `light`
  1-2, `scenes` 1-5, `linear` 1-5, `accident occurred`, `t_ai`, `t_co`, `total_frames`,
  `texts`, `causes`, `measures`, ...). Assumed container: a file at SRC's root, the first of
  `METADATA_NAMES` (or `--metadata`): JSON, either an object of records keyed by video (as
  the paper's code reads `mm-au_metadata.json`) or an array of records, or CSV with those
  column names. A record's optional `video_path` (relative to SRC) picks its folder; else
  the folder is found by `type` and `video_name` in either tree.
- COCO detections (`images`, `categories`, `annotations[].bbox` = [x, y, w, h]): per video,
  `<video>/detections.json` whose `file_name`s are the frame files (`000001.jpg`, with or
  without `images/`); else one file at SRC's root (first of `DETECTIONS_NAMES`, or
  `--detections`) whose `file_name`s are `<type>_<video>_<frame digits>.<ext>`, the naming
  of the paper's code.

Windows of `WINDOW` = 10 frames, frame numbers from 1 (REFERENCE section 7, the paper's code):
- emergency braking: the 10 frames ending at the collision, `t_co - 9 .. t_co` (the paper's
  code lists `range(t_co - 9, t_co)` and reads the objects of frame `t_co`; we keep `t_co`
  in the window so it has 10 frames and holds the frame the objects come from); only when an
  accident occurred;
- early warning: the first 10-frame window from `max(1, t_ai - 9)`, kept only when it ends
  before the emergency window starts (`t_co - 9`) (the paper's code truncates it there,
  down to 5 frames; we keep 10-frame windows and skip shorter ones);
- normal: `t_ai - 20 .. t_ai - 11`, the 10 frames ending 11 frames (0.37 s) before onset;
A window reaching outside `1 .. total_frames` (or with a frame file missing) is skipped.

MM-AU has no 3-D scene, so no rule AEB runs (`rule_action` is null): the AEB-Prompt is
written by `aeb_prompt` from the label's action (or, for half the samples, a wrong one), with
a reason from the labels: a collision `t_co - last frame` frames ahead at `FPS` for
emergency braking, a warning TTC for an early warning, rule "none" for normal.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from proto import Action, Agent, AgentAttributes, Category, Ego
from services.rule_aeb.prompt import relative_position
from training.data.qa import CriticalObject, SceneAttributes

from .common import ConvertOptions, Draft, LayoutError, Progress, Skips, write_dataset

__all__ = ["FPS", "WINDOW", "Detections", "Video", "convert", "find_videos", "frame_name",
           "load_metadata", "read_coco", "windows"]

SOURCE = "mm-au"
FPS = 30.0  # [Hz] DADA-2000 and CAP-DATA frame rate (assumed for contact times)
WINDOW = 10  # frames per window (the paper)
NORMAL_LEAD = 20  # the normal window starts this many frames before t_ai ...
NORMAL_GAP = 11  # ... and ends this many before it
MAX_OBJECTS = 3
METADATA_NAMES = ("mm-au_metadata.json", "metadata.json", "mm-au_metadata.csv", "metadata.csv")
DETECTIONS_NAMES = ("mm_au_frame_data.json", "detections.json")
VIDEO_DETECTIONS = "detections.json"
REQUIRED = ("video_name", "type", "weather", "light", "scenes", "linear", "accident occurred",
            "t_ai", "t_co", "total_frames")
WEATHERS = {1: "sunny", 2: "rainy", 3: "snowy", 4: "foggy"}
LIGHTS = {1: "day", 2: "night"}
SCENES = {1: "highway", 2: "tunnel", 3: "mountain", 4: "urban", 5: "rural"}
ROADS = {1: "arterials", 2: "curve", 3: "intersection", 4: "T-junction", 5: "ramp"}
# the 7 COCO classes: the noun, a neutral clause (MM-AU says nothing of motion), the category
CLASSES = {
    "car": ("car", "is in the traffic around the ego vehicle", Category.VEHICLE),
    "truck": ("truck", "is in the traffic around the ego vehicle", Category.VEHICLE),
    "bus": ("bus", "is in the traffic around the ego vehicle", Category.VEHICLE),
    "motorcycle": ("motorcycle", "is riding near the ego vehicle", Category.VEHICLE),
    "bicycle": ("cyclist", "is riding near the ego vehicle", Category.CYCLIST),
    "person": ("pedestrian", "is on or near the road", Category.PEDESTRIAN),
    "traffic light": ("traffic light", "regulates the road ahead", Category.STATIC),
}
# the horizontal thirds of the image -> position words, and the bearing [deg] of the stand-in
# agent that makes `relative_position` say the same words in the AEB-Prompt
THIRDS = (("ahead on the left", 45.0), ("ahead", 0.0), ("ahead on the right", -45.0))
STAND_IN_DISTANCE = 10.0  # [m] where the stand-in agent is put (its words only are used)
STAND_IN_SIZE = {Category.VEHICLE: (4.5, 1.8), Category.CYCLIST: (1.8, 0.6),
                 Category.PEDESTRIAN: (0.5, 0.5), Category.STATIC: (0.5, 0.5)}
_DIGITS = {"CAP-DATA": (6, ".jpg"), "DADA-DATA": (4, ".png")}


@dataclass(frozen=True)
class Video:
    """One video folder: which tree, its type and name, and its `images/` folder."""

    dataset: str  # CAP-DATA or DADA-DATA
    type: str
    name: str
    folder: Path

    def frame(self, n: int) -> Path:
        return self.folder / "images" / frame_name(self.dataset, n)


def frame_name(dataset: str, n: int) -> str:
    """`000001.jpg` (CAP-DATA) or `0001.png` (DADA-DATA): frame numbers from 1."""
    digits, ext = _DIGITS[dataset]
    return f"{n:0{digits}d}{ext}"


def windows(t_ai: int | None, t_co: int | None, total: int,
            accident: bool) -> dict[Action, tuple[int, int]]:
    """The first and last frame (inclusive) of each label's window (module docstring)."""
    out: dict[Action, tuple[int, int]] = {}

    def inside(first: int, last: int) -> bool:
        return 1 <= first and last <= total

    if accident and t_co is not None and inside(t_co - WINDOW + 1, t_co):
        out[Action.EMERGENCY_BRAKING] = (t_co - WINDOW + 1, t_co)
    if t_ai is not None:
        first = max(1, t_ai - WINDOW + 1)
        last = first + WINDOW - 1
        if inside(first, last) and (t_co is None or last < t_co - WINDOW + 1):
            out[Action.EARLY_WARNING] = (first, last)
        if inside(t_ai - NORMAL_LEAD, t_ai - NORMAL_GAP):
            out[Action.NORMAL] = (t_ai - NORMAL_LEAD, t_ai - NORMAL_GAP)
    return out


def _records(data: Any, path: Path) -> list[dict[str, Any]]:
    if isinstance(data, dict):
        data = list(data.values())
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise LayoutError(path, "expected a JSON object of per-video records, or an array")
    return data


def load_metadata(path: Path) -> list[dict[str, Any]]:
    """The per-video records of a JSON or CSV metadata file (all values strings)."""
    try:
        if path.suffix.lower() == ".csv":
            with path.open(newline="", encoding="utf-8-sig") as f:
                records = list(csv.DictReader(f))
        else:
            records = _records(json.loads(path.read_text(encoding="utf-8")), path)
    except (OSError, UnicodeDecodeError, ValueError, csv.Error) as exc:
        raise LayoutError(path, f"unreadable metadata ({exc})") from None
    if not records:
        raise LayoutError(path, "no video records")
    for record in records:
        missing = [k for k in REQUIRED if k not in record]
        if missing:
            raise LayoutError(path, f"record {record.get('video_name')!r} lacks {missing}")
    return records


def find_videos(root: Path) -> dict[tuple[str, str], list[Video]]:
    """Every video folder with an `images/` folder in either tree, by (type, video)."""
    found: dict[tuple[str, str], list[Video]] = {}

    def add(dataset: str, type_dir: Path) -> None:
        for video in sorted(type_dir.iterdir()):
            if (video / "images").is_dir():
                found.setdefault((type_dir.name, video.name), []).append(
                    Video(dataset, type_dir.name, video.name, video))

    cap, dada = root / "CAP-DATA", root / "DADA-DATA"
    if cap.is_dir():
        for group in sorted(p for p in cap.iterdir() if p.is_dir()):
            for type_dir in sorted(p for p in group.iterdir() if p.is_dir()):
                add("CAP-DATA", type_dir)
    if dada.is_dir():
        for type_dir in sorted(p for p in dada.iterdir() if p.is_dir()):
            add("DADA-DATA", type_dir)
    return found


def _video_at(root: Path, given: str) -> Video | None:
    folder = (root / given).resolve()
    if folder.name == "images":
        folder = folder.parent
    parts = folder.parts
    for dataset in _DIGITS:
        if dataset in parts and (folder / "images").is_dir():
            return Video(dataset, folder.parent.name, folder.name, folder)
    return None


@dataclass(frozen=True)
class _Coco:
    boxes: dict[Any, list[tuple[str, list[float]]]]  # (class name, [x, y, w, h]) by frame key
    sizes: dict[Any, tuple[int, int]]  # image (width, height) by frame key


def _frame_key(file_name: str) -> int | None:
    """A per-video file's frame: `000001.jpg` or `images/0001.png` -> 1."""
    stem = Path(file_name).name.rsplit(".", 1)[0]
    return int(stem) if stem.isdigit() else None


def _global_key(file_name: str) -> tuple[str, str, int] | None:
    """A dataset-level file's frame: `<type>_<video>_<digits>.<ext>` -> (type, video, n)."""
    stem = Path(file_name).name.rsplit(".", 1)[0]
    head, _, digits = stem.rpartition("_")
    type_, _, video = head.partition("_")
    return (type_, video, int(digits)) if digits.isdigit() and type_ and video else None


def read_coco(path: Path, key_of: Callable[[str], Any]) -> _Coco:
    """A COCO detections file, its boxes and image sizes keyed by `key_of(file_name)`."""
    try:
        coco = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise LayoutError(path, f"unreadable COCO detections ({exc})") from None
    if not isinstance(coco, dict) or not all(
            isinstance(coco.get(k), list) for k in ("images", "categories", "annotations")):
        raise LayoutError(path, "not COCO detections (needs images, categories and "
                          "annotations lists)")
    boxes: dict[Any, list[tuple[str, list[float]]]] = {}
    sizes: dict[Any, tuple[int, int]] = {}
    try:
        names = {c["id"]: str(c["name"]) for c in coco["categories"]}
        keys: dict[Any, Any] = {}
        for image in coco["images"]:
            key = key_of(str(image["file_name"]))
            if key is not None:
                keys[image["id"]] = key
                if "width" in image and "height" in image:
                    sizes[key] = (int(image["width"]), int(image["height"]))
        for ann in coco["annotations"]:
            key = keys.get(ann["image_id"])
            bbox = [float(v) for v in ann["bbox"]]
            if key is not None and len(bbox) == 4:
                boxes.setdefault(key, []).append((names.get(ann["category_id"], "object"),
                                                  bbox))
    except (KeyError, TypeError, ValueError) as exc:
        raise LayoutError(path, f"malformed COCO entry ({exc!r})") from None
    return _Coco(boxes, sizes)


class Detections:
    """COCO boxes by frame: a video's own `detections.json`, else the dataset-level file."""

    def __init__(self, root_file: Path | None) -> None:
        self._global = read_coco(root_file, _global_key) if root_file else _Coco({}, {})
        self._per_video: dict[Path, _Coco] = {}

    def boxes(self, video: Video, n: int) -> tuple[list[tuple[str, list[float]]],
                                                   tuple[int, int] | None]:
        """(class name, [x, y, w, h]) of frame `n`, and the image size when COCO gives it."""
        own = video.folder / VIDEO_DETECTIONS
        if own.is_file():
            if own not in self._per_video:
                self._per_video[own] = read_coco(own, _frame_key)
            coco, key = self._per_video[own], n
        else:
            coco, key = self._global, (video.type, video.name, n)
        return coco.boxes.get(key, []), coco.sizes.get(key)


def _int(value: Any) -> int | None:
    try:
        number = float(str(value).strip())
    except ValueError:
        return None
    return int(number) if math.isfinite(number) and number == int(number) else None


def _code(value: Any, table: dict[int, str]) -> str | None:
    return table.get(_int(value) or 0)


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image  # noqa: PLC0415 - light CLI imports: Pillow only when converting

    try:
        with Image.open(path) as image:
            return image.size
    except OSError as exc:
        raise LayoutError(path, f"unreadable image ({exc})") from None


def _objects(boxes: list[tuple[str, list[float]]], size: tuple[int, int],
             ego: Ego) -> tuple[list[CriticalObject], Agent | None]:
    """Up to 3 objects, road users by box area (nearer looks bigger) before traffic lights;
    position words from the box centre's third of the image; and the stand-in agent of the
    first road user for the AEB-Prompt."""
    width, height = size
    ranked = sorted(boxes, key=lambda b: (b[0] == "traffic light", -b[1][2] * b[1][3]))
    objects, agent = [], None
    for name, (x, y, w, h) in ranked[:MAX_OBJECTS]:
        noun, clause, category = CLASSES.get(name, (name, "is in view", Category.STATIC))
        box = (max(0, round(x)), max(0, round(y)), min(width - 1, round(x + w)),
               min(height - 1, round(y + h)))
        third = min(2, max(0, int(3 * (x + w / 2) / width)))
        words, bearing = THIRDS[third]
        if agent is None and category is not Category.STATIC:
            length, side = STAND_IN_SIZE[category]
            rad = math.radians(bearing)
            agent = Agent(id="object-1", category=category,
                          x=STAND_IN_DISTANCE * math.cos(rad),
                          y=STAND_IN_DISTANCE * math.sin(rad), heading=0.0, length=length,
                          width=side, attributes=AgentAttributes(label=noun[:32]))
            words = relative_position(ego, agent)
        objects.append(CriticalObject(noun=noun, position=words, motion=clause, box=box))
    return objects, agent


def _video_drafts(video: Video, record: dict[str, Any], detections: Detections,
                  skips: Skips) -> Iterator[Draft]:
    name = str(record["video_name"])
    attrs = [_code(record["weather"], WEATHERS), _code(record["light"], LIGHTS),
             _code(record["scenes"], SCENES), _code(record["linear"], ROADS)]
    total = _int(record["total_frames"])
    if None in attrs or total is None:
        skips.add("bad_metadata", f"{name}: weather/light/scenes/linear/total_frames")
        return
    accident = _int(record["accident occurred"]) == 1
    t_ai, t_co = _int(record["t_ai"]), _int(record["t_co"])
    t_co = t_co if t_co is not None and t_co >= 1 else None
    ego = Ego(speed=0.0)  # MM-AU knows nothing of the ego's motion
    for label, (first, last) in windows(t_ai, t_co, total, accident).items():
        frames = [video.frame(n) for n in range(first, last + 1)]
        if not all(p.is_file() for p in frames):
            skips.add("missing_frames", f"{video.dataset}/{video.type}/{name} {first}-{last}")
            continue
        boxes, size = detections.boxes(video, last)
        objects, agent = _objects(boxes, size or _image_size(frames[-1]), ego)
        contact = round((t_co - last) / FPS, 3) if accident and t_co is not None else None
        dest = f"frames/{video.dataset}/{video.type}/{video.name}"
        meta = {"source": SOURCE, "family": f"type {record['type']}",
                "t": round(last / FPS, 3), "dataset": video.dataset, "video": name,
                "type": str(record["type"]), "window": [first, last],
                "t_ai": t_ai, "t_co": t_co, "accident": accident,
                **{k: str(record[k]) for k in ("texts", "causes", "measures") if k in record}}
        yield Draft(key=(SOURCE, video.dataset, video.type, name, label.value, first),
                    episode=name, frames=[(p, f"{dest}/{p.name}") for p in frames],
                    label=label, attrs=SceneAttributes(*attrs), objects=objects, ego=ego,
                    meta=meta, agent=agent, contact_time=contact)


def _first(root: Path, names: tuple[str, ...]) -> Path | None:
    return next((root / n for n in names if (root / n).is_file()), None)


def convert(src: Path, out: Path, options: ConvertOptions, progress: Progress | None = None,
            metadata: Path | None = None, detections: Path | None = None) -> dict[str, Any]:
    """Convert the videos of SRC's metadata into `out`; returns the manifest."""
    if not src.is_dir():
        raise LayoutError(src, "not a directory")
    meta_path = metadata or _first(src, METADATA_NAMES)
    if meta_path is None:
        raise LayoutError(src, f"no metadata file (looked for {', '.join(METADATA_NAMES)})")
    for given in (meta_path, detections):
        if given is not None and not given.is_file():
            raise LayoutError(given, "no such file")
    records = load_metadata(meta_path)
    videos = find_videos(src)
    if not videos:
        raise LayoutError(src, "no video folders (expected CAP-DATA/<group>/<type>/<video>/"
                          "images/ or DADA-DATA/<type>/<video>/images/)")
    boxes = Detections(detections or _first(src, DETECTIONS_NAMES))
    if options.limit is not None:
        records = records[:options.limit]
    skips = Skips()
    found: list[tuple[dict[str, Any], Video]] = []
    for record in records:
        given = record.get("video_path")
        video = _video_at(src, str(given)) if given else None
        if video is None:
            matches = videos.get((str(record["type"]), str(record["video_name"])), [])
            if len(matches) != 1:
                skips.add("no_video" if not matches else "ambiguous_video",
                          f"type {record['type']} video {record['video_name']}")
                continue
            video = matches[0]
        found.append((record, video))
    groups = (list(_video_drafts(video, record, boxes, skips))
              for record, video in (progress(found) if progress else found))
    return write_dataset(groups, [str(r["video_name"]) for r, _ in found], out, options,
                         SOURCE, src, skips,
                         extra={"videos": len(found), "metadata": str(meta_path), "fps": FPS})
