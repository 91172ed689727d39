"""What the engine hands the model runner and gets back (no torch here)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from proto import Action, Mode

__all__ = ["Job", "Result"]


@dataclass(frozen=True)
class Job:
    """One request's model inputs."""

    pixel_values: np.ndarray  # (F, 3, H, W) float32, preprocessed
    aeb_prompt: str
    mode: Mode


@dataclass(frozen=True)
class Result:
    action: Action
    brake_probability: float
    answers: dict[str, str] = field(default_factory=dict)  # round name -> answer text
    action_source: Literal["answer", "distribution"] = "distribution"
    prefill_tokens: int = 0  # real tokens of the first forward (video placeholders included)
    fed_tokens: int = 0  # real tokens over all forwards
