"""Baselines scored beside the model on the same samples, as predictions.

- `rule`: the rule-based AEB alone. Its action is the sample's `rule_action` (what the rule
  decided on the scene), not the AEB-Prompt, which may state a flipped decision on purpose;
  brake probability 1.0 for emergency braking, else 0.0. Samples without a `rule_action`
  are skipped for it and counted.
- `normal`: always "Normal", brake probability 0.0 (the floor any method must beat).
- `frame`: a frame-only image classifier trained on the train split (the paper's YOLO-AEB
  role: vision without language), from `training.eval.frame_baseline`; skipped, with a
  note, when the train file or any frame is missing.

A baseline's decision answer is the meta-action word as a sentence ("Emergency braking."),
so the answer-based braking metrics and the confusion matrix read it like a model's answer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from proto import Action
from services.mllm_aeb.prompts import ACTION_WORDS
from training.data.schema import Sample, load_samples

from .predictions import EvalInputError, Prediction, PredictionAnswers, parse_predictions

__all__ = ["BASELINES", "Baseline", "frame_baseline", "missing_frames", "normal_baseline",
           "rule_baseline"]

BASELINES = ("rule", "normal", "frame")


@dataclass
class Baseline:
    """A baseline's predictions, the samples they answer, and why any were left out."""

    name: str
    samples: list[Sample] = field(default_factory=list)
    predictions: list[Prediction] = field(default_factory=list)
    skipped: int = 0
    note: str = ""

    @property
    def ran(self) -> bool:
        return bool(self.predictions)


def _said(sample_id: str, action: Action) -> Prediction:
    return Prediction(id=sample_id,
                      answers=PredictionAnswers(decision=f"{ACTION_WORDS[action]}."),
                      brake_probability=1.0 if action is Action.EMERGENCY_BRAKING else 0.0)


def rule_baseline(samples: Sequence[Sample]) -> Baseline:
    kept = [s for s in samples if s.rule_action is not None]
    skipped = len(samples) - len(kept)
    note = f"{skipped} sample(s) without rule_action skipped" if skipped else ""
    return Baseline("rule", kept, [_said(s.id, Action(s.rule_action)) for s in kept],
                    skipped, note)


def normal_baseline(samples: Sequence[Sample]) -> Baseline:
    return Baseline("normal", list(samples), [_said(s.id, Action.NORMAL) for s in samples])


def missing_frames(samples: Sequence[Sample], json_path: Path) -> list[Path]:
    """Frame files the samples name (relative to their JSON) that do not exist."""
    base = json_path.parent
    return [base / rel for s in samples for rel in s.video if not (base / rel).is_file()]


def frame_baseline(samples: Sequence[Sample], test_json: Path, train_json: Path, *,
                   seed: int = 0, epochs: int | None = None, progress: bool = True
                   ) -> Baseline:
    """Train the frame-only classifier on `train_json`, predict `test_json`, keep `samples`."""
    skip = Baseline("frame", skipped=len(samples))
    if not train_json.is_file():
        skip.note = f"skipped: no train split at {train_json} (pass --train)"
        return skip
    try:
        train = load_samples(train_json)
        test = load_samples(test_json)
    except (OSError, ValueError) as exc:
        skip.note = f"skipped: {train_json} unreadable ({str(exc).splitlines()[0]})"
        return skip
    if not train:
        skip.note = f"skipped: {train_json} holds no samples"
        return skip
    for name, group, path in (("train", train, train_json), ("test", test, test_json)):
        absent = missing_frames(group, path)
        if absent:
            skip.note = (f"skipped: {len(absent)} {name} frame(s) missing, e.g. {absent[0]}")
            return skip
    try:
        from .frame_baseline import frame_baseline_predictions
    except ImportError as exc:
        skip.note = f"skipped: the frame classifier is not importable ({exc})"
        return skip
    raw = frame_baseline_predictions(train_json, test_json, seed=seed, epochs=epochs,
                                     progress=progress)
    try:
        by_id = {p.id: p for p in parse_predictions(raw, "frame baseline")}
    except EvalInputError as exc:
        skip.note = f"skipped: {exc}"
        return skip
    kept = [s for s in samples if s.id in by_id]
    out = Baseline("frame", kept, [by_id[s.id] for s in kept], len(samples) - len(kept))
    if out.skipped:
        out.note = f"{out.skipped} sample(s) without a frame-baseline prediction skipped"
    return out
