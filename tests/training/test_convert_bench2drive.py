"""`dual-aeb data convert bench2drive`: windows, labels, objects, boxes, the y flip, the
rule AEB, the wrong prompts, the split and the CLI, on synthetic clips (dataset_fixtures)."""

from __future__ import annotations

import argparse
import gzip
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dataset_fixtures import B2DClip, B2DObject, write_b2d_clip
from PIL import Image

from proto import Action
from training.convert import bench2drive as b2d
from training.convert import cli
from training.convert.common import ConvertOptions, WrongPlan
from training.data.schema import Sample, dump_samples, load_samples

MAGENTA, CYAN = (255, 0, 255), (0, 255, 255)
CLIP = "ParkingCutIn_Town12_Route1_Weather3"
BRAKES = {**{k: 1.0 for k in range(45, 51)}, 54: 0.5}  # 0.5 is not braking (> 0.5 is)
# cur -> label with a 20-frame look-ahead: braking at 45..50 only
EXPECTED_LABELS = {19: Action.NORMAL, 24: Action.NORMAL, 29: Action.EARLY_WARNING,
                   34: Action.EARLY_WARNING, 39: Action.EARLY_WARNING,
                   44: Action.EARLY_WARNING, 49: Action.EMERGENCY_BRAKING, 54: Action.NORMAL}
DECISION_WORDS = {Action.EMERGENCY_BRAKING: "I decide to brake",
                  Action.EARLY_WARNING: "I decide to give an early warning",
                  Action.NORMAL: "I decide not to brake"}


def _main_objects() -> list[B2DObject]:
    return [
        B2DObject(10, 12.0, 0.0, color="200,20,20", draw=MAGENTA),  # ahead, red
        B2DObject(11, 8.0, -5.0, light_state="Brake", draw=CYAN),  # CARLA y = +5: the right
        B2DObject(12, 20.0, 9.0, cls="walker", extent=(0.3, 0.3, 0.9)),  # the left
        B2DObject(13, 30.0, 5.0),  # inside the cone, but the 4th nearest
        B2DObject(15, 15.0, 18.0),  # 23 m but 50 degrees off the heading
        B2DObject(16, -10.0, 0.0),  # behind
        B2DObject(17, 10.0, 3.0, cls="traffic_light", extent=(0.3, 0.3, 2.0)),  # not a road user
    ]


def _convert(src: Path, out: Path, **options) -> list[Sample]:
    b2d.convert(src, out, ConvertOptions(**options))
    return load_samples(out / "train.json") + load_samples(out / "test.json")


@pytest.fixture(scope="module")
def main_clip(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("b2d")
    write_b2d_clip(root, B2DClip(name=CLIP, objects=_main_objects(), brake=BRAKES))
    return root


@pytest.fixture(scope="module")
def converted(main_clip, tmp_path_factory) -> tuple[Path, list[Sample]]:
    out = tmp_path_factory.mktemp("b2d_out")
    return out, _convert(main_clip, out)


def _by_frame(samples: list[Sample]) -> dict[int, Sample]:
    return {s.meta.model_extra["frame"]: s for s in samples}


def test_window_is_the_papers_range() -> None:
    assert b2d.window(19) == [0, 4, 8, 12, 16]
    assert b2d.window(54) == list(range(35, 55, 4))


def test_samples_take_the_window_frames(converted) -> None:
    _, samples = converted
    for cur, sample in _by_frame(samples).items():
        assert sample.video == [f"frames/{CLIP}/{k:05d}.jpg" for k in range(cur - 19, cur + 1, 4)]
    assert sorted(_by_frame(samples)) == list(range(19, 60, 5))  # default stride 5


def test_labels_follow_the_brake_signal(converted) -> None:
    _, samples = converted
    labels = {cur: s.label for cur, s in _by_frame(samples).items()}
    assert labels == {**EXPECTED_LABELS, 59: Action.NORMAL}
    for sample in samples:
        assert sample.action[1] == (1.0 if sample.label is Action.EMERGENCY_BRAKING else 0.0)
        assert sample.answer("decision").startswith(
            {"normal": "Normal.", "early_warning": "Early warning.",
             "emergency_braking": "Emergency braking."}[sample.label.value])


def test_label_rule_threshold_and_lookahead() -> None:
    brakes = {k: 0.0 for k in range(40)}
    brakes[30] = 0.51
    assert b2d.label_at(brakes, 30, 20) is Action.EMERGENCY_BRAKING
    assert b2d.label_at(brakes, 10, 20) is Action.EARLY_WARNING  # 30 - 10 = 20 frames ahead
    assert b2d.label_at(brakes, 9, 20) is Action.NORMAL  # 21 frames ahead: too far
    brakes[30] = 0.5
    assert b2d.label_at(brakes, 30, 20) is Action.NORMAL


def test_objects_within_35_m_and_45_degrees_nearest_three(converted) -> None:
    _, samples = converted
    for sample in samples:
        objects = sample.meta.model_extra["objects"]
        assert {o["id"] for o in objects} == {"10", "11", "12"}
        assert sample.answer("objects").count("meters") == 3
        by_id = {o["id"]: o for o in objects}
        assert by_id["10"]["distance"] == pytest.approx(12.0, abs=0.01)
        assert by_id["11"]["distance"] == pytest.approx(math.hypot(8, 5), abs=0.01)


def test_range_and_angle_bounds(tmp_path) -> None:
    objects = [B2DObject(20, 34.0, 0.0), B2DObject(21, 36.0, 0.0),  # 34 m in, 36 m out
               B2DObject(22, 20.0, 19.9), B2DObject(23, 20.0, -20.9)]  # 44.9 deg in, 46.3 out
    write_b2d_clip(tmp_path / "src", B2DClip(name="Bounds_Town01_Route2_Weather0",
                                             frames=20, objects=objects))
    (sample,) = _convert(tmp_path / "src", tmp_path / "out")
    assert {o["id"] for o in sample.meta.model_extra["objects"]} == {"20", "22"}


def test_carla_right_is_the_egos_right(converted, main_clip) -> None:
    _, samples = converted
    positions = {o["id"]: o["position"] for o in samples[0].meta.model_extra["objects"]}
    assert positions["11"] == "ahead on the right"  # CARLA +y
    assert positions["12"] == "ahead on the left"  # CARLA -y
    assert positions["10"] == "ahead"
    path = main_clip / CLIP / "anno" / "00016.json.gz"
    anno = b2d.read_anno(path)
    pose = b2d.ego_pose(anno, path)
    agents = {a.id: a for a in b2d.actors(anno, pose, path)}
    assert agents["11"].y == pytest.approx(-5.0, abs=1e-6)
    assert agents["11"].x == pytest.approx(8.0, abs=1e-6)
    assert agents["12"].y == pytest.approx(9.0, abs=1e-6)
    states = {16: b2d.frame_state(anno, path)}
    scene = b2d.build_scene(anno, states, 16, list(agents.values()), path)
    assert {a.id: round(a.y, 6) for a in scene.agents}["11"] == -5.0
    assert scene.ego.x == 0.0 and scene.ego.heading == 0.0


def _colour_mask(image: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return (np.abs(image.astype(int) - np.array(colour)) < 60).all(axis=2)


@pytest.mark.parametrize(("object_id", "colour"), [("10", MAGENTA), ("11", CYAN)])
def test_projected_box_lands_on_the_drawn_object(converted, object_id, colour) -> None:
    out, samples = converted
    sample = samples[0]
    box = {o["id"]: o["box"] for o in sample.meta.model_extra["objects"]}[object_id]
    with Image.open(out / sample.video[-1]) as frame:  # the newest frame shown
        assert frame.size == (1600, 900)
        pixels = np.asarray(frame.convert("RGB"))
    mask = _colour_mask(pixels, colour)
    x0, y0, x1, y1 = box
    inside = mask[y0:y1 + 1, x0:x1 + 1]
    assert inside.mean() > 0.85  # the box is mostly the object
    assert inside.sum() / mask.sum() > 0.95  # and holds nearly all of it
    assert f"located at [({x0}, {y0}), ({x1}, {y1})]" in sample.answer("objects")


def test_box_behind_the_camera_is_dropped() -> None:
    sensor = {"world2cam": np.eye(4).tolist(),
              "intrinsic": [[1142.5, 0, 800], [0, 1142.5, 450], [0, 0, 1]]}
    behind = np.array([[x, y, z] for x in (-6, -4) for y in (-1, 1) for z in (-1, 1)], float)
    assert b2d.project_box(behind, sensor) is None
    ahead = behind + np.array([15.0, 0.0, 0.0])
    x0, y0, x1, y1 = b2d.project_box(ahead, sensor)
    assert x0 < 800 < x1 and y0 < 450 < y1
    straddling = behind + np.array([6.0, 0.0, 0.0])  # from 2 m behind to 0 m: clipped
    assert b2d.project_box(straddling, sensor) is not None


def test_walker_velocity_from_its_displacement(tmp_path) -> None:
    walker = B2DObject(30, 10.0, 3.0, cls="walker", extent=(0.3, 0.3, 0.9), vy=-1.5)
    write_b2d_clip(tmp_path / "src", B2DClip(name="Crossing_Town01_Route3_Weather0",
                                             frames=20, objects=[walker]))
    (sample,) = _convert(tmp_path / "src", tmp_path / "out")
    (obj,) = sample.meta.model_extra["objects"]
    assert obj["motion"] == "is crossing from the left"  # CARLA reports walker speed 0


def test_rule_aeb_runs_on_the_scene(tmp_path) -> None:
    # the ego drives at 8 m/s towards a stopped car 10 m ahead at the newest frame shown
    stopped = B2DObject(40, 16 * 0.8 + 10.0, 0.0)
    write_b2d_clip(tmp_path / "src", B2DClip(name="HardBrake_Town02_Route4_Weather0",
                                             frames=25, ego_speed=8.0, objects=[stopped],
                                             brake={k: 1.0 for k in range(25)}))
    samples = _convert(tmp_path / "src", tmp_path / "out")
    assert len(samples) == 2
    for sample in samples:
        assert sample.rule_action is Action.EMERGENCY_BRAKING
        assert sample.meta.model_extra["rule_reason"] in ("collision", "ttc")
        assert sample.meta.contact_time is not None and sample.meta.contact_time < 1.0
        if not sample.meta.prompt_wrong:  # the rule's own words
            assert sample.meta.aeb_prompt == sample.meta.model_extra["rule_prompt"]
            assert "vehicle ahead" in sample.meta.aeb_prompt or "car ahead" in \
                sample.meta.aeb_prompt


def test_scenario_attributes_from_carla_weather() -> None:
    base = {"precipitation": 0.0, "fog_density": 2.0, "sun_altitude_angle": 45.0}
    attrs = b2d.scenario_attributes({"weather": base, "command_near": 4}, "ParkingCutIn")
    assert (attrs.weather, attrs.light, attrs.scene, attrs.road) == \
        ("sunny", "day", "urban", "arterials")
    rain = b2d.scenario_attributes({"weather": {**base, "precipitation": 30.0},
                                    "command_near": 1}, "HighwayCutIn")
    assert (rain.weather, rain.scene, rain.road) == ("rainy", "highway", "intersection")
    fog = b2d.scenario_attributes({"weather": {**base, "precipitation": 60.0,
                                               "fog_density": 50.0,
                                               "sun_altitude_angle": -90.0}}, None)
    assert (fog.weather, fog.light) == ("foggy", "night")


def test_wrong_prompts_are_half_and_written_for_their_action(main_clip, tmp_path) -> None:
    samples = _convert(main_clip, tmp_path / "out", stride=1)
    assert len(samples) == 41
    wrong = [s for s in samples if s.meta.prompt_wrong]
    assert abs(len(wrong) - len(samples) / 2) <= 0.5
    for sample in samples:
        assert (sample.meta.prompt_action is not sample.label) == sample.meta.prompt_wrong
        assert DECISION_WORDS[sample.meta.prompt_action] in sample.meta.aeb_prompt
        assert sample.question("decision").startswith(sample.meta.aeb_prompt + "\n")
    # the wrong action is either of the two others
    assert len({(s.label, s.meta.prompt_action) for s in wrong}) >= 4


def test_wrong_plan_keeps_every_prefix_near_half() -> None:
    plan = WrongPlan(seed=7)
    for i, n in enumerate([41, 3, 1, 1, 5, 2, 7, 1, 9]):
        flags = plan.flags(n, f"group{i}")
        assert len(flags) == n
        assert abs(plan.wrong - plan.total / 2) <= 0.5
    assert WrongPlan(7).flags(41, "a") == WrongPlan(7).flags(41, "a")
    assert WrongPlan(7).flags(41, "a") != WrongPlan(8).flags(41, "a")


def test_streamed_files_match_dump_samples(converted, tmp_path) -> None:
    out, _ = converted
    dump_samples(load_samples(out / "train.json"), tmp_path / "again.json")
    assert (tmp_path / "again.json").read_bytes() == (out / "train.json").read_bytes()
    dump_samples(load_samples(out / "test.json"), tmp_path / "empty.json")  # no test clip
    assert (tmp_path / "empty.json").read_bytes() == (out / "test.json").read_bytes()


def test_seeded_output_is_deterministic(main_clip, tmp_path) -> None:
    _convert(main_clip, tmp_path / "a", stride=2)
    _convert(main_clip, tmp_path / "b", stride=2)
    _convert(main_clip, tmp_path / "c", stride=2, seed=1)
    assert (tmp_path / "a/train.json").read_bytes() == (tmp_path / "b/train.json").read_bytes()
    assert (tmp_path / "a/train.json").read_bytes() != (tmp_path / "c/train.json").read_bytes()


def test_split_by_clip_without_leakage(tmp_path) -> None:
    names = [f"Scenario{i}_Town0{i}_Route{i}_Weather{i}" for i in range(1, 7)]
    for name in names:
        write_b2d_clip(tmp_path / "src", B2DClip(name=name, frames=25,
                                                 objects=[B2DObject(1, 12.0, 0.0)]))
    b2d.convert(tmp_path / "src", tmp_path / "out", ConvertOptions(test_share=0.34))
    train = load_samples(tmp_path / "out/train.json")
    test = load_samples(tmp_path / "out/test.json")
    train_eps, test_eps = {s.episode for s in train}, {s.episode for s in test}
    assert not train_eps & test_eps
    assert train_eps | test_eps == set(names) and len(test_eps) == 2
    manifest = json.loads((tmp_path / "out/manifest.json").read_text())
    assert sum(manifest["counts"]["test"].values()) == len(test) == 4
    assert manifest["episodes"] == {"train": 4, "test": 2}
    assert manifest["converter_version"] and manifest["seed"] == 0


def test_nested_layout_and_missing_frames(tmp_path) -> None:
    # the layout of Bench2Drive's docs: <scenario>/Town<NN>_Weather<M>_Route<N>/
    write_b2d_clip(tmp_path / "src" / "ParkingCutIn", B2DClip(name="Town12_Weather3_Route7",
                                                              frames=25))
    (tmp_path / "src/ParkingCutIn/Town12_Weather3_Route7/camera/rgb_front/00009.jpg").unlink()
    samples = _convert(tmp_path / "src", tmp_path / "out")
    (sample,) = samples  # cur 24 lost frame 9 (its window is 5, 9, ..., 21)
    assert sample.episode == "ParkingCutIn_Town12_Weather3_Route7"
    assert (sample.meta.family, sample.meta.model_extra["route"]) == ("ParkingCutIn", 7)
    assert sample.meta.model_extra["frame"] == 19
    manifest = json.loads((tmp_path / "out/manifest.json").read_text())
    assert manifest["skipped"] == {"missing_frames": 1}


def test_every_sample_validates_and_its_frames_exist(converted) -> None:
    out, _ = converted
    for name in ("train.json", "test.json"):
        for item in json.loads((out / name).read_text()):
            sample = Sample.model_validate(item)
            assert sample.meta.source == "bench2drive" and sample.episode == CLIP
            assert all((out / frame).is_file() for frame in sample.video)
            assert len(sample.video) == 5
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["source"] == "bench2drive" and manifest["samples"] == 9
    assert 0.4 <= manifest["wrong_prompt_share"] <= 0.6


def _run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return cli.run(parser.parse_args(argv))


def test_cli_bad_paths_exit_2_naming_the_path(tmp_path, capsys, main_clip) -> None:
    missing = tmp_path / "nowhere"
    assert _run_cli(["bench2drive", str(missing), "--out", str(tmp_path / "o")]) == 2
    assert str(missing) in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert _run_cli(["bench2drive", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no Bench2Drive clip" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(main_clip / CLIP, broken / CLIP)
    bad = broken / CLIP / "anno" / "00003.json.gz"
    bad.write_bytes(b"not gzip at all")
    assert _run_cli(["bench2drive", str(broken), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "Traceback" not in err
    with gzip.open(bad, "wt") as f:
        json.dump({"speed": 0.0, "bounding_boxes": [{"class": "ego_vehicle"}]}, f)
    assert _run_cli(["bench2drive", str(broken), "--out", str(tmp_path / "o")]) == 2
    assert f"{bad}: missing key 'brake'" in capsys.readouterr().err
    assert _run_cli(["bench2drive", str(main_clip), "--out", str(tmp_path / "o"),
                     "--stride", "0"]) == 2


def test_cli_converts_and_reports(tmp_path, capsys, main_clip) -> None:
    out = tmp_path / "o"
    assert _run_cli(["bench2drive", str(main_clip / CLIP), "--out", str(out), "--limit", "1",
                     "--stride", "10"]) == 0
    assert "5 samples" in capsys.readouterr().out
    assert len(load_samples(out / "train.json") + load_samples(out / "test.json")) == 5


def test_cli_module_imports_light() -> None:
    code = ("import sys, training.convert.cli as c, argparse; c.add_arguments("
            "argparse.ArgumentParser()); heavy = {'numpy', 'PIL', 'torch', 'shapely'} & "
            "{m.split('.')[0] for m in sys.modules}; print(sorted(heavy))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=60, check=True)
    assert result.stdout.strip() == "[]"
