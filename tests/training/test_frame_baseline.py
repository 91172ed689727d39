"""The frame-only baseline learns a class drawn on the last frame, in the predictions format.

A synthetic set: 48 px noisy grey frames with a blob bottom-centre (red: emergency braking,
yellow: early warning, none: normal) on the LAST frame only; the first frame of each window
shows another class's cue, so a model that read it would fail.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from proto import Action
from services.mllm_aeb.prompts import ACTION_WORDS, AEB_TOKEN, parse_action
from training.data.qa import conversation
from training.data.schema import Sample, SampleMeta, brake_target, dump_samples, load_samples
from training.eval.frame_baseline import (
    BRAKE_CLASS,
    CLASSES,
    FrameClassifier,
    frame_baseline_predictions,
    load_last_frames,
    predict,
    train_classifier,
)

FRAME_PX = 48  # synthetic frame side; ROAD_CROP keeps a 32 px square of it
INPUT_PX = 32  # network input in these tests (no resampling of the crop)
BLOB_PX = 7
JITTER_PX = 4  # blob centre offset, each axis
BLOB_RGB = {Action.EMERGENCY_BRAKING: (230, 30, 30), Action.EARLY_WARNING: (240, 200, 30)}
N_TRAIN_PER_CLASS = 16
N_TEST_PER_CLASS = 8
EPOCHS = 15  # learnt by ~8 steps; twice that for margin
BATCH = 16
MIN_ACCURACY = 0.8  # chance is 1/3


def _frame(label: Action, rng: np.random.Generator) -> Image.Image:
    pixels = rng.integers(60, 120, size=(FRAME_PX, FRAME_PX, 1)).repeat(3, axis=2)
    if label in BLOB_RGB:
        cx = FRAME_PX // 2 + int(rng.integers(-JITTER_PX, JITTER_PX + 1))
        cy = FRAME_PX * 3 // 4 + int(rng.integers(-JITTER_PX, JITTER_PX + 1))
        half = BLOB_PX // 2
        pixels[cy - half:cy + half + 1, cx - half:cx + half + 1] = BLOB_RGB[label]
    return Image.fromarray(pixels.astype(np.uint8))


def _write_split(folder: Path, name: str, per_class: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    text_rng = random.Random(seed)
    samples = []
    for k in range(per_class):
        for c, label in enumerate(CLASSES):
            episode = f"{name}-{k}-{c}"
            decoy = CLASSES[(c + 1) % len(CLASSES)]  # the first frame shows another class
            video = [f"frames/{episode}/0.png", f"frames/{episode}/1.png"]
            (folder / "frames" / episode).mkdir(parents=True)
            _frame(decoy, rng).save(folder / video[0])
            _frame(label, rng).save(folder / video[1])
            turns = conversation("<image>\nQ1", "A1", "Q2", "A2", "Q3",
                                 f"{ACTION_WORDS[label]}. Why. {AEB_TOKEN}")
            samples.append(Sample(id=f"{episode}-{text_rng.random():.6f}", video=video,
                                  conversations=turns, action=(0.0, brake_target(label)),
                                  label=label, rule_action=Action.NORMAL, episode=episode,
                                  meta=SampleMeta(source="sim")))
    path = folder / f"{name}.json"
    dump_samples(samples, path)
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("frames")
    return (_write_split(root, "train", N_TRAIN_PER_CLASS, seed=1),
            _write_split(root, "test", N_TEST_PER_CLASS, seed=2))


def _arrays(path: Path) -> tuple[np.ndarray, np.ndarray]:
    samples = load_samples(path)
    images = load_last_frames(samples, path.parent, INPUT_PX)
    return images, np.array([CLASSES.index(s.label) for s in samples])


def test_load_last_frames_reads_the_last_frame_cropped(dataset: tuple[Path, Path]) -> None:
    images, labels = _arrays(dataset[0])
    assert images.shape == (len(labels), 3, INPUT_PX, INPUT_PX) and images.dtype == np.uint8
    red = (images[:, 0].astype(int) - images[:, 1]).max(axis=(1, 2))  # (N,) reddest pixel
    is_braking = labels == CLASSES.index(Action.EMERGENCY_BRAKING)
    assert (red[is_braking] > 150).all() and (red[~is_braking] < 100).all()


def test_the_model_is_small() -> None:
    assert 50_000 < sum(p.numel() for p in FrameClassifier().parameters()) < 150_000


def test_classifier_learns_the_last_frame_cue(dataset: tuple[Path, Path]) -> None:
    train_images, train_labels = _arrays(dataset[0])
    test_images, test_labels = _arrays(dataset[1])
    model = train_classifier(train_images, train_labels, epochs=EPOCHS, batch_size=BATCH,
                             progress=False)
    probs = predict(model, test_images)
    assert probs.shape == (len(test_labels), len(CLASSES))
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-6)
    assert (probs.argmax(axis=1) == test_labels).mean() >= MIN_ACCURACY


def test_predictions_format_and_determinism(dataset: tuple[Path, Path]) -> None:
    train_json, test_json = dataset
    first = frame_baseline_predictions(train_json, test_json, seed=3, epochs=EPOCHS,
                                       progress=False, size=INPUT_PX)
    again = frame_baseline_predictions(train_json, test_json, seed=3, epochs=EPOCHS,
                                       progress=False, size=INPUT_PX)
    assert first == again
    test = load_samples(test_json)
    assert [p["id"] for p in first] == [s.id for s in test]
    hits = 0
    for pred, sample in zip(first, test, strict=True):
        assert set(pred) == {"id", "answers", "brake_probability"}
        assert 0.0 <= pred["brake_probability"] <= 1.0
        decision = pred["answers"]["decision"]
        action = parse_action(decision)
        assert action is not None and decision == f"{ACTION_WORDS[action]}."
        hits += action is sample.label
        if action is Action.EMERGENCY_BRAKING:  # argmax class has the largest probability
            assert pred["brake_probability"] >= 1 / len(CLASSES)
    assert hits / len(test) >= MIN_ACCURACY
    assert CLASSES[BRAKE_CLASS] is Action.EMERGENCY_BRAKING
