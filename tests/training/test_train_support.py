"""Helpers of the `test_train_*` tests (no tests here): synthetic data folders written with the
data builder's own QA templates (several phrasings, wrong AEB-Prompts, `<AEB>` endings),
noise frames, the embedded tiny model, and a runner of `dual-aeb train` in-process."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
from PIL import Image

from proto import Action
from training.data import qa
from training.data.schema import Sample, SampleMeta, sample_id

__all__ = ["LABELS", "make_data", "make_samples", "train_cli", "write_split"]

LABELS = (Action.EMERGENCY_BRAKING, Action.EARLY_WARNING, Action.NORMAL)
PROMPTS = {
    Action.EMERGENCY_BRAKING: "Initial decision: A collision with the red car ahead is expected "
                              "in 1.2 seconds, and I decide to brake.",
    Action.EARLY_WARNING: "Initial decision: A collision with the red car ahead is expected in "
                          "2.6 seconds, and I decide to warn the driver.",
    Action.NORMAL: "Initial decision: No collision is expected within the next 3.0 seconds, "
                   "and I decide not to brake.",
}


def make_samples(n: int, *, seed: int = 0, frames: int = 2, canonical: bool = False,
                 tag: str = "s") -> list[Sample]:
    """`n` samples cycling through the three labels; `canonical`: the service's questions."""
    rng = random.Random(seed)
    attrs = qa.SceneAttributes("rainy", "night", "urban", "intersection")
    car = qa.CriticalObject("car", "ahead", "is stopped", color="red", box=(10, 12, 30, 28))
    out = []
    for i in range(n):
        label = LABELS[i % 3]
        shown = LABELS[(i + (i // 3) % 2) % 3]  # every other round of labels: a wrong prompt
        prompt = PROMPTS[shown]
        if canonical:
            questions = (f"<image>\n{qa.SCENARIO_QUESTIONS[0]}", qa.OBJECTS_QUESTIONS[0],
                         f"{prompt}\n{qa.DECISION_QUESTIONS[0]}")
        else:
            questions = (qa.scenario_question(rng), qa.objects_question(rng),
                         qa.decision_question(prompt, rng))
        turns = qa.conversation(
            questions[0], qa.scenario_answer(attrs, rng), questions[1],
            qa.objects_answer([car], rng), questions[2],
            qa.decision_answer(label, rng, obj=car, contact_time=1.2))
        out.append(Sample(
            id=sample_id(tag, seed, i), video=[f"frames/{tag}{i}/{f}.png" for f in range(frames)],
            conversations=turns, action=(0.0, 1.0 if label is Action.EMERGENCY_BRAKING else 0.0),
            label=label, rule_action=shown, episode=f"{tag}{i}",
            meta=SampleMeta(source="sim", aeb_prompt=prompt)))
    return out


def write_split(path: Path, samples: list[Sample], *, size: int = 24) -> Path:
    """`samples` as a JSON array at `path`, their frames as noise PNGs beside it; an
    emergency sample's frames carry a bright block so the picture says something too."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([s.to_json() for s in samples]))
    for k, s in enumerate(samples):
        for f, rel in enumerate(s.video):
            rng = np.random.default_rng(1000 * k + f)
            pixels = rng.integers(0, 120, (size, size, 3), dtype=np.uint8)
            if s.label is Action.EMERGENCY_BRAKING:
                pixels[size // 4: size // 2, size // 4: 3 * size // 4, 0] = 255
            (path.parent / rel).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(pixels).save(path.parent / rel)
    return path


def make_data(root: Path, *, n_train: int = 6, n_test: int = 3, frames: int = 2,
              size: int = 24) -> Path:
    """A data folder: train.json, test.json and frames/."""
    write_split(root / "train.json", make_samples(n_train, frames=frames, tag="tr"), size=size)
    write_split(root / "test.json", make_samples(n_test, seed=1, frames=frames, tag="te"),
                size=size)
    return root


def train_cli(*args: str | Path) -> int:
    from cli.main import main

    return main(["train", *map(str, args)])
