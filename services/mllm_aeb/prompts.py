"""The paper's three sub-tasks as a multi-round ChatML (Qwen) conversation. Pure text.

    <|im_start|>system\nYou are an intelligent driving assistant.<|im_end|>\n
    <|im_start|>user\n<video>\nDescribe the environmental conditions ...<|im_end|>\n
    <|im_start|>assistant\n{scenario}<|im_end|>\n
    <|im_start|>user\nWhat should I be aware of ...<|im_end|>\n
    <|im_start|>assistant\n{objects}<|im_end|>\n
    <|im_start|>user\n{AEB-Prompt}\nConsidering the current driving conditions, ...<|im_end|>\n
    <|im_start|>assistant\n{decision} <AEB>

A prompt is a list of `Piece`s: text, or `VIDEO` where the video placeholder tokens go (their
number depends on the frame count, so the runner expands it). In `decision` and `signal` modes
the video opens the decision round, the only one asked.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Final

from proto import Action, Mode

__all__ = [
    "ACTION_WORDS",
    "AEB_TOKEN",
    "IM_END",
    "IM_START",
    "PAD_TOKEN",
    "Q_DECISION",
    "Q_OBJECTS",
    "Q_SCENARIO",
    "ROUND_NAMES",
    "SPECIAL_TOKENS",
    "SYSTEM",
    "VIDEO",
    "VIDEO_TOKEN",
    "Piece",
    "Round",
    "continuation",
    "decision_question",
    "opening",
    "parse_action",
    "render",
    "rounds",
    "sanitize",
]

SYSTEM: Final = "You are an intelligent driving assistant."
Q_SCENARIO: Final = ("Describe the environmental conditions in the video where the ego car "
                     "is driving.")
Q_OBJECTS: Final = "What should I be aware of while driving in this area?"
Q_DECISION: Final = "Considering the current driving conditions, what should I do?"

IM_START: Final = "<|im_start|>"
IM_END: Final = "<|im_end|>"
PAD_TOKEN: Final = "<|endoftext|>"  # Qwen2's pad and end-of-text
IMAGE_TOKEN: Final = "<image>"
VIDEO_TOKEN: Final = "<video>"
AEB_TOKEN: Final = "<AEB>"
SPECIAL_TOKENS: Final = (PAD_TOKEN, IM_START, IM_END, IMAGE_TOKEN, VIDEO_TOKEN, AEB_TOKEN)

# The answer of the decision round starts with one of these (paper, Sec. 3.3).
ACTION_WORDS: Final[dict[Action, str]] = {
    Action.NORMAL: "Normal",
    Action.EARLY_WARNING: "Early warning",
    Action.EMERGENCY_BRAKING: "Emergency braking",
}
ROUND_NAMES: Final = ("scenario", "objects", "decision")


class _Video:
    def __repr__(self) -> str:
        return "VIDEO"


VIDEO: Final = _Video()
Piece = str | _Video


@dataclass(frozen=True)
class Round:
    name: str  # one of ROUND_NAMES
    question: str
    with_video: bool


def sanitize(text: str) -> str:
    """Client text with every special-token string removed, so it cannot open a turn or add
    placeholders (removal repeats until stable: `<vi<video>deo>` does not survive)."""
    previous = None
    while previous != text:
        previous = text
        for token in SPECIAL_TOKENS:
            text = text.replace(token, "")
    return text


def decision_question(aeb_prompt: str) -> str:
    """The decision round's question, prefixed with the AEB-Prompt when there is one."""
    prompt = sanitize(aeb_prompt).strip()
    return f"{prompt}\n{Q_DECISION}" if prompt else Q_DECISION


def rounds(mode: Mode, aeb_prompt: str) -> list[Round]:
    """The rounds a mode asks, in order (`signal` asks the decision round without answering)."""
    decision = decision_question(aeb_prompt)
    if mode is Mode.FULL:
        return [Round("scenario", Q_SCENARIO, True), Round("objects", Q_OBJECTS, False),
                Round("decision", decision, False)]
    return [Round("decision", decision, True)]


def _user(question: str, with_video: bool) -> list[Piece]:
    head = f"{IM_START}user\n"
    tail = f"{question}{IM_END}\n{IM_START}assistant\n"
    return [head, VIDEO, "\n" + tail] if with_video else [head + tail]


def opening(first: Round) -> list[Piece]:
    """System turn plus the first user turn, ending where the assistant starts to answer."""
    system = f"{IM_START}system\n{SYSTEM}{IM_END}\n"
    pieces = _user(first.question, first.with_video)
    if isinstance(pieces[0], str):
        pieces[0] = system + pieces[0]
    return pieces


def continuation(next_round: Round) -> list[Piece]:
    """Closes the previous answer and asks the next round (fed on top of the KV cache)."""
    pieces = _user(next_round.question, next_round.with_video)
    if isinstance(pieces[0], str):
        pieces[0] = f"{IM_END}\n" + pieces[0]
    return pieces


def render(mode: Mode, aeb_prompt: str, answers: dict[str, str]) -> str:
    """The whole conversation as text (documentation and tests; the runner feeds it in pieces)."""
    asked = rounds(mode, aeb_prompt)
    out: list[Piece] = []
    for i, rnd in enumerate(asked):
        out += opening(rnd) if i == 0 else continuation(rnd)
        out.append(answers.get(rnd.name, ""))
    out.append(f" {AEB_TOKEN}")
    return "".join(VIDEO_TOKEN if p is VIDEO else p for p in out)  # type: ignore[misc]


_ACTION_RE = re.compile(r"^\W*(normal|early[\s_-]*warning|emergency[\s_-]*braking)\b",
                        re.IGNORECASE)


def parse_action(answer: str | None) -> Action | None:
    """The meta-action a decision answer starts with, or None if it starts with none."""
    if not answer:
        return None
    match = _ACTION_RE.match(answer)
    if match is None:
        return None
    word = match.group(1).lower()
    if word.startswith("normal"):
        return Action.NORMAL
    return Action.EARLY_WARNING if word.startswith("early") else Action.EMERGENCY_BRAKING
