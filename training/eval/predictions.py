"""The predictions file: what a model (ours, a baseline, an outside one) answered per sample.

    [{"id": "<sample id>",
      "answers": {"scenario": "...", "objects": "...", "decision": "Emergency braking. ..."},
      "brake_probability": 0.93}, ...]

Every answer is optional (a decision-only model gives `decision` alone), and so is
`brake_probability` (a text-only model has no head); what is absent is not scored. Unknown
keys are refused so that a misspelt field fails loudly instead of scoring as missing.
`dual-aeb eval --model` writes this file beside its report, and `--predictions` scores one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

__all__ = ["EvalInputError", "Prediction", "PredictionAnswers", "check_ids", "dump_predictions",
           "load_predictions", "parse_predictions"]


class EvalInputError(ValueError):
    """Bad input to `dual-aeb eval` (exit code 2): the message names the file and problem."""


class PredictionAnswers(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: str | None = None
    objects: str | None = None
    decision: str | None = None


class Prediction(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(min_length=1)
    answers: PredictionAnswers = Field(default_factory=PredictionAnswers)
    brake_probability: float | None = Field(None, ge=0.0, le=1.0)

    @field_validator("brake_probability")
    @classmethod
    def _finite(cls, value: float | None) -> float | None:
        if value is not None and not math.isfinite(value):
            raise ValueError("must be a finite number in [0, 1]")
        return value

    def answer(self, task: str) -> str | None:
        return getattr(self.answers, task)


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "item"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}: {err['msg']}{more}"


def parse_predictions(data: object, source: str = "predictions") -> list[Prediction]:
    """Validate decoded JSON; raises EvalInputError naming the item and field."""
    if not isinstance(data, list):
        raise EvalInputError(f"{source}: expected a JSON array of predictions, got "
                             f"{type(data).__name__}")
    out: list[Prediction] = []
    seen: set[str] = set()
    for i, item in enumerate(data):
        try:
            pred = Prediction.model_validate(item)
        except ValidationError as exc:
            ident = item.get("id") if isinstance(item, dict) else None
            named = f" (id {ident!r})" if isinstance(ident, str) else ""
            raise EvalInputError(f"{source}: item {i}{named}: {_first_error(exc)}") from None
        if pred.id in seen:
            raise EvalInputError(f"{source}: item {i}: id {pred.id!r} appears twice")
        seen.add(pred.id)
        out.append(pred)
    return out


def load_predictions(path: str | Path) -> list[Prediction]:
    path = Path(path)
    if not path.is_file():
        raise EvalInputError(f"predictions file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise EvalInputError(f"{path}: not valid JSON ({exc})") from None
    return parse_predictions(data, str(path))


def check_ids(predictions: Iterable[Prediction], known: Sequence[str], source: str,
              data: str) -> None:
    """Every prediction must name a sample of the data file."""
    known_set = set(known)
    unknown = [p.id for p in predictions if p.id not in known_set]
    if unknown:
        raise EvalInputError(f"{source}: {len(unknown)} id(s) not in {data}, e.g. "
                             f"{unknown[0]!r}")


def dump_predictions(predictions: Sequence[Prediction], path: str | Path) -> None:
    rows = [p.model_dump(mode="json", exclude_none=True) for p in predictions]
    Path(path).write_text(json.dumps(rows, indent=1) + "\n")
