"""What both converters share: the input error, the draft of a sample, the paper's 50 %
wrong-initial-decision trick, the decision round, the frames, the split and the output files.

A converter turns its dataset into `Draft`s: the frames, the label and the scenario and object
annotations of one sample, plus what the AEB-Prompt is written from (the rule decision when a
3-D scene let the rule AEB run, the most critical agent, the contact time). `write_dataset`
takes them one clip or video at a time (so memory does not grow with the dataset), gives
half of them a wrong initial decision, writes every prompt with
`services.rule_aeb.prompt.aeb_prompt` (never by editing strings), and streams
`train.json` and `test.json` (split 9:1 by episode, decided before any sample is made, in
`dump_samples`' format), `manifest.json` and the frames.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import textwrap
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from proto import Action, Agent, Ego, Reason, RuleDecision
from services.rule_aeb.config import RuleConfig
from services.rule_aeb.prompt import aeb_prompt
from training.data.qa import (
    CriticalObject,
    SceneAttributes,
    conversation,
    decision_answer,
    decision_question,
    objects_answer,
    objects_question,
    scenario_answer,
    scenario_question,
)
from training.data.schema import Sample, SampleMeta, brake_target, sample_id

__all__ = ["CONVERTER_VERSION", "ConvertOptions", "Draft", "LayoutError", "Progress", "Skips",
           "WrongPlan", "build_sample", "place_frames", "stated_reason", "pick_test_episodes",
           "write_dataset"]

CONVERTER_VERSION = "1.0"
WRONG_PROMPT_SHARE = 0.5  # the paper: 50 % of the training data has a wrong initial decision
DEFAULT_TEST_SHARE = 0.1  # the paper's 9:1 split
_RULE = RuleConfig()
HORIZON = _RULE.horizon  # [s] the horizon the AEB-Prompt names ("within the next 3.0 seconds")
# [s] contact times an initial decision states, as the graded rule policy would decide them:
# braking when the infraction is at most `emergency_time` ahead, a warning up to the horizon
STATED_TIMES = {
    Action.EMERGENCY_BRAKING: (0.0, _RULE.emergency_time),
    Action.EARLY_WARNING: (_RULE.emergency_time, _RULE.horizon),
}
STATED_RULES = {Action.EMERGENCY_BRAKING: "collision", Action.EARLY_WARNING: "warning_ttc"}
LABELS = tuple(Action)

T = TypeVar("T")
Progress = Callable[[Iterable[T]], Iterable[T]]


class LayoutError(Exception):
    """The input is not in the layout the converter expects; names the offending path."""

    def __init__(self, path: str | Path, message: str) -> None:
        super().__init__(f"{path}: {message}")
        self.path = Path(path)
        self.message = message


@dataclass
class Skips:
    """Why windows or inputs were left out, counted, with the first few examples."""

    counts: Counter = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)
    max_examples: int = 20

    def add(self, reason: str, example: str) -> None:
        self.counts[reason] += 1
        if len(self.examples) < self.max_examples:
            self.examples.append(f"{reason}: {example}")

    def as_dict(self) -> dict[str, Any]:
        return {"skipped": dict(sorted(self.counts.items())), "skipped_examples": self.examples}


@dataclass(frozen=True)
class ConvertOptions:
    seed: int = 0
    stride: int = 5  # Bench2Drive: frames between sampled current frames (0.5 s at 10 Hz)
    test_share: float = DEFAULT_TEST_SHARE
    limit: int | None = None  # read at most this many clips / videos

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ValueError(f"stride must be at least 1, not {self.stride}")
        if not 0.0 <= self.test_share < 1.0:
            raise ValueError(f"test_share must be in [0, 1), not {self.test_share}")
        if self.limit is not None and self.limit < 1:
            raise ValueError(f"limit must be at least 1, not {self.limit}")


@dataclass
class Draft:
    """One sample before its AEB-Prompt is chosen.

    `key`: the parts of the sample id; `frames`: (source file, destination relative to the
    output folder), oldest first; `agent`: whom a written (not rule-made) prompt names for a
    collision or a warning; `rule`: the rule AEB's decision (None where no 3-D scene exists);
    `contact_time`: [s] the ground-truth or estimated time to contact, None when unknown;
    `meta`: SampleMeta fields beyond the scenario attributes and the prompt's."""

    key: tuple[Any, ...]
    episode: str
    frames: list[tuple[Path, str]]
    label: Action
    attrs: SceneAttributes
    objects: list[CriticalObject]
    ego: Ego
    meta: dict[str, Any]
    steer: float = 0.0
    agent: Agent | None = None
    rule: RuleDecision | None = None
    contact_time: float | None = None

    @property
    def id(self) -> str:
        return sample_id(*self.key)


class WrongPlan:
    """Which drafts get a wrong initial decision, group by group: half of each group (the
    odd one out going wherever keeps the running total nearest half), the members drawn by
    a generator seeded with the seed and the group, so that at any point the wrong ones
    are within half a sample of `WRONG_PROMPT_SHARE` of all and a group's choice does not
    depend on the others'."""

    def __init__(self, seed: int, share: float = WRONG_PROMPT_SHARE) -> None:
        self.seed, self.share = seed, share
        self.total = self.wrong = 0

    def flags(self, n: int, group: str) -> list[bool]:
        k = math.floor(self.share * n)
        if k < self.share * n and self.wrong + k < self.share * (self.total + n):
            k += 1
        chosen = set(random.Random(f"wrong-prompts:{self.seed}:{group}").sample(range(n), k))
        self.total += n
        self.wrong += k
        return [i in chosen for i in range(n)]


def stated_reason(action: Action, contact_time: float | None, rng: random.Random) -> Reason:
    """The reason a written initial decision of `action` states.

    Normal states that nothing fired. A collision or a warning states `contact_time` (the
    caller passes the ground truth for a correct decision); without one, a time drawn from
    the range in which the graded rule policy would decide `action` (`STATED_TIMES`), so that
    a wrong decision reads like a real (wrong) rule decision, not a self-contradicting one."""
    if action is Action.NORMAL:
        return Reason(rule="none")
    if contact_time is not None:
        when = max(contact_time, 0.0)
    else:
        low, high = STATED_TIMES[action]
        when = rng.uniform(max(low, 0.1), high)
    return Reason(rule=STATED_RULES[action], infraction_time=round(when, 3))


def prompt_for(draft: Draft, action: Action, rng: random.Random) -> str:
    """The AEB-Prompt stating `action`: the rule AEB's own when it decided `action`, else one
    written by `aeb_prompt` from `stated_reason` (with the draft's contact time when `action`
    is the label, a drawn one when it is a wrong decision)."""
    if draft.rule is not None and draft.rule.action is action:
        return draft.rule.aeb_prompt
    agent = None if action is Action.NORMAL else draft.agent
    truth = draft.contact_time if action is draft.label else None
    return aeb_prompt(action, stated_reason(action, truth, rng), draft.ego, agent, HORIZON)


def build_sample(draft: Draft, wrong: bool, seed: int) -> Sample:
    """The finished sample; the prompt's action is the label, or (when `wrong`) one of the
    two other actions drawn at random. Text phrasings are drawn from a generator seeded by
    the seed and the sample id, so a sample does not depend on the others."""
    sid = draft.id
    rng = random.Random(f"{seed}:{sid}")
    action = draft.label
    if wrong:
        action = rng.choice([a for a in LABELS if a is not draft.label])
    prompt = prompt_for(draft, action, rng)
    top = draft.objects[0] if draft.objects else None
    turns = conversation(
        scenario_question(rng), scenario_answer(draft.attrs, rng),
        objects_question(rng), objects_answer(draft.objects, rng),
        decision_question(prompt, rng),
        decision_answer(draft.label, rng, obj=top, contact_time=draft.contact_time))
    meta = SampleMeta(weather=draft.attrs.weather, light=draft.attrs.light,
                      scene=draft.attrs.scene, road=draft.attrs.road,
                      contact_time=draft.contact_time, prompt_action=action,
                      prompt_wrong=action is not draft.label, aeb_prompt=prompt, **draft.meta)
    return Sample(id=sid, video=[dst for _, dst in draft.frames], conversations=turns,
                  action=(float(draft.steer), brake_target(draft.label)), label=draft.label,
                  rule_action=draft.rule.action if draft.rule is not None else None,
                  episode=draft.episode, meta=meta)


def place_frames(out: Path, frames: Iterable[tuple[Path, str]]) -> int:
    """Hard-link (or, across file systems, copy) each frame to `out / destination`; returns
    how many were placed. A destination already there is kept (the same source frame)."""
    placed = 0
    for src, dst in frames:
        target = out / dst
        if target.exists():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src, target)
        except OSError:
            shutil.copyfile(src, target)
        placed += 1
    return placed


def pick_test_episodes(episodes: Iterable[str], test_share: float, seed: int) -> set[str]:
    """The episodes of the test split: round(test_share x episodes) of them, at least one
    when there are two or more and the share is positive (and never all), drawn seeded."""
    ordered = sorted(set(episodes))
    random.Random(f"split:{seed}").shuffle(ordered)
    n_test = round(test_share * len(ordered))
    if test_share > 0 and len(ordered) >= 2:
        n_test = min(max(n_test, 1), len(ordered) - 1)
    return set(ordered[:n_test])


class _ArrayWriter:
    """A JSON array written one item at a time, byte for byte as `dump_samples` writes it."""

    def __init__(self, path: Path) -> None:
        self._file = path.open("w", encoding="utf-8")
        self._file.write("[")
        self.count = 0

    def add(self, sample: Sample) -> None:
        text = textwrap.indent(json.dumps(sample.to_json(), indent=1), " ")
        self._file.write(("," if self.count else "") + "\n" + text)
        self.count += 1

    def close(self) -> None:
        self._file.write("\n]\n" if self.count else "]\n")
        self._file.close()


def _counts(counter: Counter) -> dict[str, int]:
    return {label.value: counter.get(label, 0) for label in LABELS}


def write_dataset(groups: Iterable[list[Draft]], episodes: Iterable[str], out: Path,
                  options: ConvertOptions, source: str, src: Path, skips: Skips | None = None,
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Finish the drafts, a clip's or a video's at a time, into `out/train.json` and
    `out/test.json` (by `pick_test_episodes` of `episodes`, the episodes the groups will hold),
    `out/frames/` and `out/manifest.json`; returns the manifest."""
    out.mkdir(parents=True, exist_ok=True)
    test_set = pick_test_episodes(episodes, options.test_share, options.seed)
    plan = WrongPlan(options.seed)
    writers = {False: _ArrayWriter(out / "train.json"), True: _ArrayWriter(out / "test.json")}
    counts = {False: Counter(), True: Counter()}
    seen_episodes: dict[bool, set[str]] = {False: set(), True: set()}
    frames = wrong = rule_made = rule_right = 0
    try:
        for drafts in groups:
            if not drafts:
                continue
            flags = plan.flags(len(drafts), drafts[0].id)
            for draft, flag in zip(drafts, flags, strict=True):
                sample = build_sample(draft, flag, options.seed)
                side = sample.episode in test_set
                writers[side].add(sample)
                counts[side][sample.label] += 1
                seen_episodes[side].add(sample.episode)
                wrong += bool(sample.meta.prompt_wrong)
                if sample.rule_action is not None:
                    rule_made += 1
                    rule_right += sample.rule_action is sample.label
            frames += place_frames(out, [(path, dst) for d in drafts for path, dst in d.frames])
    finally:
        for writer in writers.values():
            writer.close()
    total = plan.total
    manifest: dict[str, Any] = {
        "source": source,
        "src": str(src),
        "converter_version": CONVERTER_VERSION,
        "seed": options.seed,
        "stride": options.stride,
        "test_share": options.test_share,
        "limit": options.limit,
        "samples": total,
        "frames": frames,
        "counts": {"all": _counts(counts[False] + counts[True]), "train": _counts(counts[False]),
                   "test": _counts(counts[True])},
        "episodes": {"train": len(seen_episodes[False]), "test": len(seen_episodes[True])},
        "wrong_prompt_share": round(wrong / total, 4) if total else None,
        "rule_agreement": round(rule_right / rule_made, 4) if rule_made else None,
    }
    manifest.update(extra or {})
    if skips is not None:
        manifest.update(skips.as_dict())
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest
