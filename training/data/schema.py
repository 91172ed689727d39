"""One training sample in the LLaVA-NeXT conversation format the paper's code reads.

    {"id": "<sha256>", "video": ["frames/<episode>/<tick>.png", ...],
     "conversations": [{"from": "human", "value": "<image>\\n<Q1>"}, {"from": "gpt", ...},
                       {"from": "human", "value": "<Q2>"},          {"from": "gpt", ...},
                       {"from": "human", "value": "<AEB-Prompt>\\n<Q3>"}, {"from": "gpt",
                        "value": "Emergency braking. ... <AEB>"}],
     "action": [steer, brake], "label": "emergency_braking", "rule_action": "normal",
     "episode": "<episode id>", "meta": {...}}

`video` paths are relative to the JSON file. The first human turn carries LLaVA-NeXT's
`<image>` placeholder (it stands for the whole frame window, as in the paper's video data).
`action[1]` is the brake target of the head: 1.0 for `emergency_braking`, else 0.0 (the
paper's BSG convention). `meta` holds what the manifest and the evaluation group by.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from proto import Action

__all__ = ["IMAGE_PLACEHOLDER", "ROUNDS", "Sample", "SampleMeta", "Turn", "brake_target",
           "dump_samples", "load_samples", "sample_id"]

IMAGE_PLACEHOLDER = "<image>"
ROUNDS = ("scenario", "objects", "decision")  # the three QA rounds, in order


class Turn(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    from_: Literal["human", "gpt"] = Field(alias="from")
    value: str


class SampleMeta(BaseModel):
    """What a sample was made from (free-form beyond these keys)."""

    model_config = ConfigDict(extra="allow")

    source: str = Field(description="sim, bench2drive or mm-au")
    family: str | None = None
    weather: str | None = None
    light: str | None = None
    scene: str | None = None
    road: str | None = None
    t: float | None = Field(None, description="[s] the decision moment in the episode")
    contact_time: float | None = Field(None, description="[s] ground-truth time to contact")
    prompt_action: Action | None = Field(None, description="the decision the AEB-Prompt states")
    prompt_wrong: bool | None = Field(None, description="the prompt's decision != label")
    aeb_prompt: str | None = Field(None, description="the AEB-Prompt of the third human turn")


class Sample(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str
    video: list[str] = Field(min_length=1)
    conversations: list[Turn] = Field(min_length=6, max_length=6)
    action: tuple[float, float]
    label: Action
    rule_action: Action | None = None
    episode: str
    meta: SampleMeta

    @field_validator("conversations")
    @classmethod
    def _alternating(cls, turns: list[Turn]) -> list[Turn]:
        for i, turn in enumerate(turns):
            if turn.from_ != ("human" if i % 2 == 0 else "gpt"):
                raise ValueError(f"turn {i} must be from {'human' if i % 2 == 0 else 'gpt'}")
        return turns

    def question(self, round_name: str) -> str:
        return self.conversations[2 * ROUNDS.index(round_name)].value

    def answer(self, round_name: str) -> str:
        return self.conversations[2 * ROUNDS.index(round_name) + 1].value

    @property
    def aeb_prompt(self) -> str:
        """The AEB-Prompt the decision round was asked with ('' when none): `meta.aeb_prompt`,
        else the third human turn up to its last line (the question)."""
        if self.meta.aeb_prompt is not None:
            return self.meta.aeb_prompt
        head, _, _ = self.question("decision").rpartition("\n")
        return head.strip()

    @property
    def answers(self) -> dict[str, str]:
        return {name: self.answer(name) for name in ROUNDS}

    def to_json(self) -> dict:
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)


def brake_target(label: Action | str) -> float:
    """The head's target: 1 for emergency braking, else 0 (the paper's BSG convention)."""
    return 1.0 if Action(label) is Action.EMERGENCY_BRAKING else 0.0


def sample_id(*parts: object) -> str:
    """A stable id: the sha256 of the parts' text (the paper's ids are sha256 hex)."""
    return hashlib.sha256("\x1f".join(map(str, parts)).encode()).hexdigest()


def load_samples(path: str | Path) -> list[Sample]:
    """A JSON array of samples (validated)."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a JSON array of samples")
    return [Sample.model_validate(item) for item in data]


def dump_samples(samples: list[Sample], path: str | Path) -> None:
    Path(path).write_text(json.dumps([s.to_json() for s in samples], indent=1) + "\n")
