"""One method's report block: the metrics of its predictions on the samples (pure, no I/O).

    {"n": ...,
     "braking": {"precision", "recall", "f1", "tp", "fp", "fn", "tn", "n", "threshold",
                 "average_precision", "ece", "reliability": [...], "pr_curve": [...],
                 "confusion": {label: {predicted: count}}},
     "braking_text": {"brak": {...counts...}, "meta_action": {...counts...}},
     "text": {"scenario" | "objects" | "decision": {"bleu4", "meteor", "rougeL", "n"}},
     "text_all": {"bleu4", "meteor", "rougeL", "n"}}

`braking` comes from the brake probability (samples that have one); `braking.confusion` and
`braking_text` from the decision answer (samples that have one); `text` per task over the
samples answering that task, `text_all` over every scored answer of every task (the paper's
table has one B4 / M / R-L column). A metric with nothing to score is None.
"""

from __future__ import annotations

from collections.abc import Sequence

from tqdm import tqdm

from training.data.schema import ROUNDS, Sample

from . import metrics
from .predictions import Prediction

__all__ = ["TASKS", "score_method"]

TASKS = ROUNDS  # scenario, objects, decision


def score_method(samples: Sequence[Sample], predictions: Sequence[Prediction], *,
                 threshold: float = 0.5, text: bool = True, wordnet=None,
                 progress: bool = False, desc: str = "text metrics") -> dict:
    """`predictions[i]` answers `samples[i]`. `text=False` leaves the text metrics None (for
    baselines whose answers are a meta-action word, not generated text)."""
    if len(samples) != len(predictions):
        raise ValueError(f"{len(samples)} samples for {len(predictions)} predictions")
    for s, p in zip(samples, predictions, strict=True):
        if s.id != p.id:
            raise ValueError(f"sample {s.id!r} paired with the prediction of {p.id!r}")

    with_prob = [(s, p) for s, p in zip(samples, predictions, strict=True)
                 if p.brake_probability is not None]
    labels = [s.label for s, _ in with_prob]
    probs = [float(p.brake_probability) for _, p in with_prob]  # type: ignore[arg-type]
    truth = [metrics.is_emergency(a) for a in labels]
    braking = metrics.braking_from_probability(labels, probs, threshold).to_dict()
    braking.update(
        threshold=threshold,
        average_precision=metrics.average_precision(truth, probs),
        ece=metrics.expected_calibration_error(truth, probs),
        reliability=metrics.reliability_table(truth, probs),
        pr_curve=[list(point) for point in metrics.pr_curve(truth, probs)])

    decided = [(s, p.answer("decision")) for s, p in zip(samples, predictions, strict=True)
               if p.answer("decision") is not None]
    d_labels = [s.label for s, _ in decided]
    d_answers = [a for _, a in decided]
    braking["confusion"] = metrics.confusion_matrix(d_labels, d_answers)
    braking_text = {rule: metrics.braking_from_answers(d_labels, d_answers, rule).to_dict()
                    for rule in ("brak", "meta_action")}

    pairs = {task: [(s.answer(task), p.answer(task))
                    for s, p in zip(samples, predictions, strict=True)
                    if p.answer(task) is not None] if text else [] for task in TASKS}
    total = sum(len(v) for v in pairs.values())
    text_block: dict[str, dict] = {}
    every: list[dict] = []
    with tqdm(total=total, desc=desc, unit="answer", disable=not progress or not total,
              leave=False) as bar:
        for task in TASKS:
            scores = []
            for reference, hypothesis in pairs[task]:
                scores.append(metrics.pair_scores(reference, hypothesis, wordnet))
                bar.update()
            text_block[task] = metrics.mean_scores(scores)
            every.extend(scores)
    return {"n": len(samples), "braking": braking, "braking_text": braking_text,
            "text": text_block, "text_all": metrics.mean_scores(every)}
