"""`dual-aeb data convert mm-au`: windows around t_ai / t_co, frame names of both trees, the
objects of the last frame, the metadata codes, the containers, the prompts, the split and
the CLI, on synthetic MM-AU roots (dataset_fixtures)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
from dataset_fixtures import MMVideo, write_mm_au

from proto import Action
from training.convert import cli, mm_au
from training.convert.common import ConvertOptions
from training.data.schema import Sample, load_samples

EB, EW, N = Action.EMERGENCY_BRAKING, Action.EARLY_WARNING, Action.NORMAL
PERSON_AT_50 = ("person", [100.0, 200.0, 60.0, 150.0])  # left third of 1280 px
CAR = ("car", [600.0, 300.0, 200.0, 120.0])


def _videos() -> list[MMVideo]:
    return [
        MMVideo("CAP-DATA", "12", "000123", boxes={50: [CAR, PERSON_AT_50], 19: [CAR]}),
        MMVideo("DADA-DATA", "3", "001", weather="2", light="2", scenes="5", linear="3",
                boxes={30: [("bus", [1300.0, 100.0, 200.0, 300.0])]}),
    ]


def _convert(src: Path, out: Path, **options) -> list[Sample]:
    mm_au.convert(src, out, ConvertOptions(**options))
    return load_samples(out / "train.json") + load_samples(out / "test.json")


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> tuple[Path, list[Sample]]:
    root = write_mm_au(tmp_path_factory.mktemp("mmau") / "MM-AU", _videos())
    out = tmp_path_factory.mktemp("mmau_out")
    return out, _convert(root, out)


def _by(samples: list[Sample]) -> dict[tuple[str, Action], Sample]:
    return {(s.meta.model_extra["dataset"], s.label): s for s in samples}


@pytest.mark.parametrize(("t_ai", "t_co", "total", "accident", "expected"), [
    (30, 50, 60, {"1"}, {EB: (41, 50), EW: (21, 30), N: (10, 19)}),
    (21, 50, 60, {"1"}, {EB: (41, 50), EW: (12, 21), N: (1, 10)}),  # normal starts at 1
    (20, 50, 60, {"1"}, {EB: (41, 50), EW: (11, 20)}),  # t_ai - 20 = 0: outside
    (5, 50, 60, {"1"}, {EB: (41, 50), EW: (1, 10)}),  # early warning from max(1, t_ai - 9)
    (30, 39, 60, {"1"}, {EB: (30, 39), N: (10, 19)}),  # 30 is not before t_co - 9 = 30
    (30, 40, 60, {"1"}, {EB: (31, 40), EW: (21, 30), N: (10, 19)}),  # 30 is before 31
    (30, 9, 60, {"1"}, {N: (10, 19)}),  # t_co - 9 = 0: outside
    (30, 61, 60, {"1"}, {EW: (21, 30), N: (10, 19)}),  # t_co past the last frame
    (30, 50, 60, set(), {EW: (21, 30), N: (10, 19)}),  # no accident: no emergency window
])
def test_windows_around_t_ai_and_t_co(t_ai, t_co, total, accident, expected) -> None:
    assert mm_au.windows(t_ai, t_co, total, bool(accident)) == expected


def test_frame_names_six_and_four_digits() -> None:
    assert mm_au.frame_name("CAP-DATA", 1) == "000001.jpg"
    assert mm_au.frame_name("DADA-DATA", 41) == "0041.png"


def test_samples_hold_the_windows_frames(converted) -> None:
    out, samples = converted
    by = _by(samples)
    assert len(samples) == 6
    cap = by[("CAP-DATA", EB)]
    assert cap.video == [f"frames/CAP-DATA/12/000123/{n:06d}.jpg" for n in range(41, 51)]
    dada = by[("DADA-DATA", EW)]
    assert dada.video == [f"frames/DADA-DATA/3/001/{n:04d}.png" for n in range(21, 31)]
    assert by[("DADA-DATA", N)].video[0].endswith("/0010.png")
    for sample in samples:
        assert len(sample.video) == mm_au.WINDOW
        assert all((out / frame).is_file() for frame in sample.video)
        assert sample.action == (0.0, 1.0 if sample.label is EB else 0.0)
        assert sample.episode == sample.meta.model_extra["video"]


def test_objects_come_from_the_last_frame(converted) -> None:
    by = _by(converted[1])
    answer = by[("CAP-DATA", EB)].answer("objects")  # frame 50: car and person
    assert "A car ahead, located at [(600, 300), (800, 420)]" in answer
    assert "A pedestrian ahead on the left, located at [(100, 200), (160, 350)]" in answer
    assert answer.index("car") < answer.index("pedestrian")  # bigger box first
    assert "car" in by[("CAP-DATA", N)].answer("objects")  # frame 19
    assert "located at" not in by[("CAP-DATA", EW)].answer("objects")  # frame 30: none
    bus = by[("DADA-DATA", EW)].answer("objects")  # frame 30 of DADA: a bus on the right
    assert "A bus ahead on the right, located at [(1300, 100), (1500, 400)]" in bus
    assert "meters" not in answer + bus  # MM-AU has no distances


def test_attributes_from_the_metadata_codes(converted) -> None:
    by = _by(converted[1])
    cap, dada = by[("CAP-DATA", N)].meta, by[("DADA-DATA", N)].meta
    assert (cap.weather, cap.light, cap.scene, cap.road) == ("sunny", "day", "urban",
                                                             "arterials")
    assert (dada.weather, dada.light, dada.scene, dada.road) == ("rainy", "night", "rural",
                                                                 "intersection")


def test_prompts_have_no_rule_and_half_are_wrong(converted) -> None:
    samples = converted[1]
    assert sum(bool(s.meta.prompt_wrong) for s in samples) == len(samples) // 2
    words = {EB: "I decide to brake", EW: "I decide to give an early warning",
             N: "I decide not to brake"}
    for sample in samples:
        assert sample.rule_action is None
        assert (sample.meta.prompt_action is not sample.label) == sample.meta.prompt_wrong
        assert words[sample.meta.prompt_action] in sample.meta.aeb_prompt
        assert sample.question("decision").startswith(sample.meta.aeb_prompt + "\n")
        if sample.meta.prompt_action is N:
            assert "No collision is expected" in sample.meta.aeb_prompt
    eb = _by(samples)[("CAP-DATA", EB)]
    assert eb.meta.contact_time == 0.0  # the window ends at the collision frame
    assert _by(samples)[("CAP-DATA", EW)].meta.contact_time == pytest.approx(20 / mm_au.FPS,
                                                                             abs=1e-3)


@pytest.mark.parametrize(("container", "detections"), [("csv", "global"), ("list", "global"),
                                                       ("csv", "per-video")])
def test_other_containers_give_the_same_samples(converted, tmp_path, container,
                                                detections) -> None:
    root = write_mm_au(tmp_path / "MM-AU", _videos(), container=container,
                       detections=detections)
    _convert(root, tmp_path / "out")
    for name in ("train.json", "test.json"):
        assert (tmp_path / "out" / name).read_text() == (converted[0] / name).read_text()


def test_windows_outside_the_video_or_missing_frames_are_skipped(tmp_path) -> None:
    videos = [MMVideo("DADA-DATA", "7", "002", t_ai=15, t_co=22),  # only EB: 13..22
              MMVideo("DADA-DATA", "7", "003", accident="0"),  # no EB
              MMVideo("CAP-DATA", "12", "000124", group="11-20")]
    root = write_mm_au(tmp_path / "MM-AU", videos)
    (root / videos[2].folder / "images" / "000045.jpg").unlink()
    samples = _convert(root, tmp_path / "out")
    got = sorted((s.meta.model_extra["video"], s.label.value) for s in samples)
    assert got == [("000124", "early_warning"), ("000124", "normal"),
                   ("002", "emergency_braking"), ("003", "early_warning"), ("003", "normal")]
    manifest = json.loads((tmp_path / "out/manifest.json").read_text())
    assert manifest["skipped"] == {"missing_frames": 1}


def test_split_by_video_without_leakage(tmp_path) -> None:
    videos = [MMVideo("DADA-DATA", str(t), f"{i:03d}") for t in (1, 2) for i in range(1, 6)]
    root = write_mm_au(tmp_path / "MM-AU", videos)
    mm_au.convert(root, tmp_path / "out", ConvertOptions(test_share=0.2, seed=3))
    train = load_samples(tmp_path / "out/train.json")
    test = load_samples(tmp_path / "out/test.json")
    assert test and not {s.episode for s in train} & {s.episode for s in test}
    assert len(train) + len(test) == 30
    assert sum(bool(s.meta.prompt_wrong) for s in train + test) == 15


def _run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return cli.run(parser.parse_args(argv))


def test_cli_bad_layouts_exit_2_naming_the_path(tmp_path, capsys) -> None:
    out = str(tmp_path / "out")
    (tmp_path / "bare").mkdir()
    assert _run_cli(["mm-au", str(tmp_path / "bare"), "--out", out]) == 2
    assert f"{tmp_path / 'bare'}: no metadata file" in capsys.readouterr().err
    root = write_mm_au(tmp_path / "MM-AU", _videos()[:1])
    meta = root / "mm-au_metadata.json"
    records = json.loads(meta.read_text())
    del next(iter(records.values()))["t_co"]
    meta.write_text(json.dumps(records))
    assert _run_cli(["mm-au", str(root), "--out", out]) == 2
    err = capsys.readouterr().err
    assert str(meta) in err and "t_co" in err and "Traceback" not in err
    write_mm_au(tmp_path / "ok", _videos()[:1])
    coco = tmp_path / "ok" / _videos()[0].folder / "detections.json"
    coco.write_text('{"images": []}')
    assert _run_cli(["mm-au", str(tmp_path / "ok"), "--out", out]) == 2
    assert f"{coco}: not COCO detections" in capsys.readouterr().err
    assert _run_cli(["mm-au", str(tmp_path / "ok"), "--out", out,
                     "--metadata", str(tmp_path / "none.json")]) == 2
    assert str(tmp_path / "none.json") in capsys.readouterr().err


def test_cli_converts(tmp_path, capsys) -> None:
    root = write_mm_au(tmp_path / "MM-AU", _videos())
    assert _run_cli(["mm-au", str(root), "--out", str(tmp_path / "out"), "--limit", "1"]) == 0
    assert "3 samples" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "out/manifest.json").read_text())
    assert manifest["source"] == "mm-au" and manifest["videos"] == 1
    for item in json.loads((tmp_path / "out/train.json").read_text()):
        Sample.model_validate(item)
