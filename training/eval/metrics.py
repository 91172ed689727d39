"""The paper's open-loop metrics as pure functions (no I/O; NLTK and rouge_score load lazily).

Braking signal (BSG), the paper's definition: positive = emergency braking needed (label
`emergency_braking`); TP = emergency braking correctly triggered, TN = correctly not triggered
(early warning / normal), FP = triggered when not needed, FN = needed and missed.
Precision = TP / (TP + FP), recall = TP / (TP + FN); None where the denominator is 0 (e.g.
precision of a method that never brakes) rather than a made-up 0.

"Triggered" is read three ways:
- from the braking head: `brake_probability >= threshold` (default 0.5);
- from the decision answer, the paper's rule (its code): the answer contains the substring
  "brak" (case-sensitive). Our answers start "Emergency braking", "Early warning" or "Normal"
  and their reasons may say "prepare to brake" or "no braking is needed", which this rule
  counts as braking too: it is reported for comparison with the paper, not trusted alone;
- from the decision answer's meta-action, parsed as the service does
  (`services.mllm_aeb.prompts.parse_action`): triggered iff it starts "Emergency braking";
  an answer that starts with no meta-action counts as not triggered.

Calibration: the brake probability against the binary target (the paper's BSG: 1 for
emergency braking), 10 equal-width bins [0, 0.1), ..., [0.9, 1.0] (1.0 in the last one);
ECE = sum over bins of (bin count / N) * |mean probability - fraction positive|.

Text (TG), the paper's code's conventions: BLEU-4 = NLTK `sentence_bleu` with smoothing
`method4` on whitespace tokens; METEOR = NLTK `meteor_score` on whitespace tokens (NLTK
lowercases inside, and matches stems and WordNet synonyms); ROUGE-L = `rouge_score` rougeL
F-measure with the Porter stemmer (its tokenizer lowercases and drops punctuation).
References and answers go in verbatim: no lowercasing by us, `<AEB>` kept.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

from proto import Action
from services.mllm_aeb.prompts import parse_action

__all__ = ["BRAK", "CALIBRATION_BINS", "LABELS", "UNPARSED", "BinaryCounts",
           "average_precision", "binary_counts", "bleu4", "brak_rule", "braking_from_answers",
           "braking_from_probability", "confusion_matrix", "expected_calibration_error",
           "is_emergency", "mean_scores", "meta_action_rule", "meteor", "pair_scores",
           "pr_curve", "reliability_table", "rouge_l", "text_scores"]

LABELS: tuple[Action, ...] = (Action.NORMAL, Action.EARLY_WARNING, Action.EMERGENCY_BRAKING)
UNPARSED = "unparsed"  # the confusion column of answers that start with no meta-action
BRAK = "brak"  # the paper's code: a decision answer containing this counts as braking
CALIBRATION_BINS = 10


# ---- braking ---------------------------------------------------------------------------


@dataclass(frozen=True)
class BinaryCounts:
    """TP/FP/FN/TN of "emergency braking triggered" against "emergency braking needed"."""

    tp: int
    fp: int
    fn: int
    tn: int

    @property
    def n(self) -> int:
        return self.tp + self.fp + self.fn + self.tn

    @property
    def precision(self) -> float | None:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else None

    @property
    def recall(self) -> float | None:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else None

    @property
    def f1(self) -> float | None:
        p, r = self.precision, self.recall
        if p is None or r is None or p + r == 0:
            return None if p is None or r is None else 0.0
        return 2 * p * r / (p + r)

    def to_dict(self) -> dict:
        return {"precision": self.precision, "recall": self.recall, "f1": self.f1,
                "tp": self.tp, "fp": self.fp, "fn": self.fn, "tn": self.tn, "n": self.n}


def is_emergency(label: Action | str) -> bool:
    """The positive class: emergency braking needed."""
    return Action(label) is Action.EMERGENCY_BRAKING


def binary_counts(truth: Sequence[bool], predicted: Sequence[bool]) -> BinaryCounts:
    if len(truth) != len(predicted):
        raise ValueError(f"{len(truth)} truths for {len(predicted)} predictions")
    tp = sum(t and p for t, p in zip(truth, predicted, strict=True))
    fp = sum(p and not t for t, p in zip(truth, predicted, strict=True))
    fn = sum(t and not p for t, p in zip(truth, predicted, strict=True))
    return BinaryCounts(tp=tp, fp=fp, fn=fn, tn=len(truth) - tp - fp - fn)


def braking_from_probability(labels: Sequence[Action | str], probabilities: Sequence[float],
                             threshold: float = 0.5) -> BinaryCounts:
    """Counts with "triggered" = the head's probability >= threshold."""
    return binary_counts([is_emergency(a) for a in labels],
                         [p >= threshold for p in probabilities])


def brak_rule(answer: str) -> bool:
    """The paper's code's rule: the decision answer contains "brak" (case-sensitive)."""
    return BRAK in answer


def meta_action_rule(answer: str) -> bool:
    """The decision answer starts with the meta-action "Emergency braking"."""
    return parse_action(answer) is Action.EMERGENCY_BRAKING


_ANSWER_RULES = {"brak": brak_rule, "meta_action": meta_action_rule}


def braking_from_answers(labels: Sequence[Action | str], answers: Sequence[str],
                         rule: str = "brak") -> BinaryCounts:
    """Counts with "triggered" read from the decision answer by `rule` ("brak" or
    "meta_action", see the module docstring)."""
    triggered = _ANSWER_RULES[rule]
    return binary_counts([is_emergency(a) for a in labels], [triggered(a) for a in answers])


def confusion_matrix(labels: Sequence[Action | str], answers: Sequence[str | None]
                     ) -> dict[str, dict[str, int]]:
    """Label (row) x meta-action parsed from the decision answer (column); answers that start
    with none (or are missing) count in the "unparsed" column."""
    columns = [a.value for a in LABELS] + [UNPARSED]
    matrix = {a.value: dict.fromkeys(columns, 0) for a in LABELS}
    for label, answer in zip(labels, answers, strict=True):
        parsed = parse_action(answer)
        matrix[Action(label).value][parsed.value if parsed else UNPARSED] += 1
    return matrix


# ---- ranking and calibration of the brake probability ------------------------------------


def pr_curve(truth: Sequence[bool], scores: Sequence[float]
             ) -> list[tuple[float, float, float]]:
    """(threshold, precision, recall) at every distinct score, highest first: "triggered" =
    score >= threshold. Empty when there are no positives (recall undefined)."""
    positives = sum(truth)
    if positives == 0 or not scores:
        return []
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    curve, tp, fp = [], 0, 0
    for k, i in enumerate(order):
        tp += bool(truth[i])
        fp += not truth[i]
        if k + 1 < len(order) and scores[order[k + 1]] == scores[i]:
            continue  # ties share one threshold
        curve.append((float(scores[i]), tp / (tp + fp), tp / positives))
    return curve


def average_precision(truth: Sequence[bool], scores: Sequence[float]) -> float | None:
    """AP = sum_k (R_k - R_{k-1}) P_k over the PR curve's thresholds (R_0 = 0), the
    step-wise, uninterpolated form (scikit-learn's). None without positives."""
    curve = pr_curve(truth, scores)
    if not curve:
        return None
    ap, last_recall = 0.0, 0.0
    for _, precision, recall in curve:
        ap += (recall - last_recall) * precision
        last_recall = recall
    return ap


def _bin(probability: float, bins: int) -> int:
    return min(max(int(probability * bins), 0), bins - 1)


def reliability_table(truth: Sequence[bool], probabilities: Sequence[float],
                      bins: int = CALIBRATION_BINS) -> list[dict]:
    """Per equal-width bin: its range, count, mean probability and fraction positive (None
    for an empty bin)."""
    groups: list[list[int]] = [[] for _ in range(bins)]
    for i, p in enumerate(probabilities):
        groups[_bin(p, bins)].append(i)
    rows = []
    for b, members in enumerate(groups):
        n = len(members)
        rows.append({"lo": b / bins, "hi": (b + 1) / bins, "n": n,
                     "mean_probability": (sum(probabilities[i] for i in members) / n
                                          if n else None),
                     "positive_rate": sum(bool(truth[i]) for i in members) / n if n else None})
    return rows


def expected_calibration_error(truth: Sequence[bool], probabilities: Sequence[float],
                               bins: int = CALIBRATION_BINS) -> float | None:
    """sum_b (n_b / N) |mean probability_b - fraction positive_b|; None for no samples."""
    if not probabilities:
        return None
    total = len(probabilities)
    return sum(row["n"] / total * abs(row["mean_probability"] - row["positive_rate"])
               for row in reliability_table(truth, probabilities, bins) if row["n"])


# ---- text ------------------------------------------------------------------------------


def bleu4(reference: str, hypothesis: str) -> float:
    """NLTK sentence BLEU-4, smoothing method4, whitespace tokens."""
    from nltk.translate.bleu_score import SmoothingFunction, sentence_bleu

    with warnings.catch_warnings():  # NLTK warns on zero n-gram overlaps; 0 is the answer
        warnings.simplefilter("ignore")
        return float(sentence_bleu([reference.split()], hypothesis.split(),
                                   smoothing_function=SmoothingFunction().method4))


@lru_cache(maxsize=1)
def _rouge():
    from rouge_score import rouge_scorer

    return rouge_scorer.RougeScorer(["rougeL"], use_stemmer=True)


def rouge_l(reference: str, hypothesis: str) -> float:
    """rouge_score's ROUGE-L F-measure with the Porter stemmer."""
    return float(_rouge().score(reference, hypothesis)["rougeL"].fmeasure)


def meteor(reference: str, hypothesis: str, wordnet) -> float:
    """NLTK METEOR on whitespace tokens with the given WordNet reader (see `.wordnet`)."""
    from nltk.translate.meteor_score import meteor_score

    return float(meteor_score([reference.split()], hypothesis.split(), wordnet=wordnet))


def pair_scores(reference: str, hypothesis: str, wordnet=None) -> dict[str, float | None]:
    """BLEU-4, METEOR (None without a WordNet reader) and ROUGE-L of one answer."""
    return {"bleu4": bleu4(reference, hypothesis),
            "meteor": meteor(reference, hypothesis, wordnet) if wordnet is not None else None,
            "rougeL": rouge_l(reference, hypothesis)}


def mean_scores(scores: Sequence[dict[str, float | None]]) -> dict:
    """Means of `pair_scores` results (None where a metric is None or nothing was scored)."""
    out: dict = {"n": len(scores)}
    for key in ("bleu4", "meteor", "rougeL"):
        values = [s[key] for s in scores]
        out[key] = (math.fsum(values) / len(values)  # type: ignore[arg-type]
                    if values and all(v is not None for v in values) else None)
    return out


def text_scores(pairs: Sequence[tuple[str, str]], wordnet=None) -> dict:
    """Mean BLEU-4 / METEOR / ROUGE-L over (reference, hypothesis) pairs, and their count."""
    return mean_scores([pair_scores(r, h, wordnet) for r, h in pairs])
