"""`dual-aeb data build` on a small build: balance, split, wrong prompts, format, frames."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cli.main import main
from proto import Action
from services.mllm_aeb.prompts import ACTION_WORDS, AEB_TOKEN, parse_action
from training.data.build import BuildConfig, build
from training.data.schema import IMAGE_PLACEHOLDER, brake_target, load_samples

N = 36
WEATHER_STEMS = {"sunny": ("sunny", "clear", "bright"), "rainy": ("rain",), "snowy": ("snow",),
                 "foggy": ("fog",)}
DECISION_WORDS = {Action.EMERGENCY_BRAKING: "I decide to brake.",
                  Action.EARLY_WARNING: "I decide to give an early warning.",
                  Action.NORMAL: "I decide not to brake."}


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data")
    assert main(["data", "build", "--out", str(out), "--samples", str(N), "--workers", "1",
                 "--frame-size", "128", "--seed", "3", "--test-share", "0.5",
                 "--no-progress"]) == 0
    return out


def _all(out: Path):
    return load_samples(out / "train.json") + load_samples(out / "test.json")


def test_classes_are_balanced(built: Path) -> None:
    samples = _all(built)
    assert len(samples) == N
    counts = {a: sum(s.label is a for s in samples) for a in Action}
    assert counts == {a: N // 3 for a in Action}
    manifest = json.loads((built / "manifest.json").read_text())
    assert manifest["by_class"] == {a.value: N // 3 for a in Action}
    assert sum(manifest["by_family"].values()) == N


def test_split_is_by_episode(built: Path) -> None:
    train, test = load_samples(built / "train.json"), load_samples(built / "test.json")
    assert train and test
    assert not {s.episode for s in train} & {s.episode for s in test}
    assert not {p for s in train for p in s.video} & {p for s in test for p in s.video}


def test_half_the_prompts_are_wrong_and_written_by_the_prompt_writer(built: Path) -> None:
    samples = _all(built)
    wrong = [s for s in samples if s.meta.prompt_action is not s.label]
    assert abs(len(wrong) / len(samples) - 0.5) <= 0.05
    assert all(s.meta.prompt_wrong == (s.meta.prompt_action is not s.label) for s in samples)
    for s in samples:
        assert s.aeb_prompt.startswith("Initial decision: ")
        assert s.aeb_prompt.endswith(DECISION_WORDS[s.meta.prompt_action])
        if s.meta.prompt_action is s.rule_action:
            continue  # the rule AEB's own prompt (right or wrong)
        # written on another action: it reads like the rule writer's own sentence for it
        if s.meta.prompt_action is Action.NORMAL:
            assert s.aeb_prompt.startswith("Initial decision: No collision is expected")
        else:
            when = float(re.search(r"in (\d+\.\d) seconds", s.aeb_prompt).group(1))
            band = (0.4, 2.0) if s.meta.prompt_action is Action.EMERGENCY_BRAKING else (2.0, 3.0)
            assert band[0] <= when <= band[1], s.aeb_prompt


def test_each_split_and_label_has_half_its_prompts_wrong(built: Path) -> None:
    for name in ("train.json", "test.json"):
        samples = load_samples(built / name)
        for label in Action:
            group = [s for s in samples if s.label is label]
            wrong = sum(s.meta.prompt_action is not label for s in group)
            assert wrong == round(0.5 * len(group)), (name, label)


def test_the_conversation_has_the_papers_form(built: Path) -> None:
    for s in _all(built):
        turns = s.conversations
        assert [t.from_ for t in turns] == ["human", "gpt"] * 3
        assert turns[0].value.startswith(IMAGE_PLACEHOLDER + "\n")
        assert turns[4].value.startswith(s.aeb_prompt + "\n")
        decision = s.answer("decision")
        assert decision.startswith(ACTION_WORDS[s.label] + ".")
        assert decision.endswith(AEB_TOKEN) and parse_action(decision) is s.label
        assert s.action[1] == brake_target(s.label)
        assert s.rule_action is not None
        words = WEATHER_STEMS[s.meta.weather]
        assert any(w in s.answer("scenario") for w in words), s.answer("scenario")


def test_frames_exist_as_png_windows(built: Path) -> None:
    referenced = set()
    for s in _all(built):
        assert len(s.video) == 5
        ticks = [int(Path(p).stem) for p in s.video]
        assert np.all(np.diff(ticks) == 4)  # 0.4 s apart at 10 Hz
        for p in s.video:
            referenced.add(p)
            img = Image.open(built / p)
            assert img.format == "PNG" and img.size == (128, 128)
    on_disk = {f"frames/{p.parent.name}/{p.name}" for p in (built / "frames").glob("*/*.png")}
    assert on_disk == referenced  # no orphan frames left behind


def test_boxes_in_the_answers_lie_inside_the_frame(built: Path) -> None:
    boxes = 0
    for s in _all(built):
        for m in re.finditer(r"\[\((\d+), (\d+)\), \((\d+), (\d+)\)\]", s.answer("objects")):
            x0, y0, x1, y1 = map(int, m.groups())
            assert 0 <= x0 < x1 <= 127 and 0 <= y0 < y1 <= 127
            boxes += 1
    assert boxes > 0


def test_the_result_does_not_depend_on_the_worker_count(tmp_path: Path) -> None:
    outs = []
    for workers in (1, 2):
        cfg = BuildConfig(out=tmp_path / f"w{workers}", samples=9, seed=5, frame_size=64,
                          workers=workers, round_size=4)
        build(cfg, progress=False)
        outs.append(cfg.out)
    for name in ("train.json", "test.json"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes()


def test_bad_arguments_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["data", "build", "--out", str(tmp_path), "--samples", "2"]) == 2
    assert "--samples" in capsys.readouterr().err
