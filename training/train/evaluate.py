"""The per-epoch evaluation: `dual-aeb eval --model` on the model being trained, in memory.

The service's `ModelRunner` wraps the live `DualAEBModel` (no save and reload), and
`training.eval.predict.predict` / `training.eval.score.score_method` run and score it exactly
as `dual-aeb eval` does; METEOR is skipped (it needs WordNet set up, and BLEU-4 / ROUGE-L say
enough during training). The full score block goes to OUT/eval/epoch-<n>.json, the headline
numbers to eval_log.jsonl.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from training.data.schema import Sample

__all__ = ["evaluate", "headline"]


def evaluate(model, samples: Sequence[Sample], data_path: Path, *, mode: str,
             batch_size: int, max_new_tokens: int, progress: bool, autocast=None) -> dict:
    """The score block of `score_method` for `samples` (model put back in train mode)."""
    from contextlib import nullcontext

    from proto import Mode
    from services.mllm_aeb.config import MLLMSettings
    from services.mllm_aeb.runner import ModelRunner
    from training.eval.predict import predict
    from training.eval.score import score_method

    was_training = model.llava.training
    model.eval()
    try:
        settings = MLLMSettings(max_new_tokens=max_new_tokens)
        runner = ModelRunner(model, max_new_tokens=max_new_tokens)
        with autocast if autocast is not None else nullcontext():
            preds = predict(runner, settings, samples, data_path, mode=Mode(mode),
                            batch_size=batch_size, progress=progress)
        return score_method(samples, preds, text=True, wordnet=None)
    finally:
        model.train(was_training)


def headline(report: dict) -> dict:
    """The numbers eval_log.jsonl keeps: head P/R (threshold 0.5), the answer's meta-action
    P/R, and the decision round's BLEU-4 / ROUGE-L."""
    braking = report["braking"]
    answer = report["braking_text"]["meta_action"]
    decision = report["text"]["decision"]
    return {"n": report["n"], "precision": braking["precision"], "recall": braking["recall"],
            "f1": braking["f1"], "average_precision": braking["average_precision"],
            "ece": braking["ece"], "answer_precision": answer["precision"],
            "answer_recall": answer["recall"], "decision_bleu4": decision["bleu4"],
            "decision_rougeL": decision["rougeL"]}
