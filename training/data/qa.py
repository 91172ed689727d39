"""The paper's three QA rounds as templates, filled with ground truth. Pure text.

Every question and answer sentence has several phrasings (the paper had GPT-4 write them;
ours are written by hand), drawn with the caller's `random.Random`, so a seed reproduces a
sample. The MLLM service asks the canonical questions (`services.mllm_aeb.prompts`); they
are the first phrasing of each list and are drawn most often.

Answers of the decision round start with the meta-action word exactly as the service parses
it (`ACTION_WORDS`) and end with `<AEB>`, the token whose hidden state feeds the head.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass

from proto import Action
from services.mllm_aeb.prompts import ACTION_WORDS, AEB_TOKEN, Q_DECISION, Q_OBJECTS, Q_SCENARIO

from .schema import IMAGE_PLACEHOLDER, Turn

__all__ = ["CANONICAL_SHARE", "CriticalObject", "SceneAttributes", "conversation",
           "decision_answer", "decision_question", "object_sentence", "objects_answer",
           "objects_question", "scenario_answer", "scenario_question"]

CANONICAL_SHARE = 0.5  # how often the service's own question is drawn

WEATHERS = ("sunny", "rainy", "snowy", "foggy")
LIGHTS = ("day", "night")
SCENES = ("highway", "tunnel", "mountain", "urban", "rural")
ROADS = ("arterials", "curve", "intersection", "T-junction", "ramp")

SCENARIO_QUESTIONS = (
    Q_SCENARIO,
    "What are the environmental details captured in this driving video?",
    "Describe the weather, lighting and road where the ego vehicle is driving.",
    "What kind of environment is the ego car driving through in this video?",
)
OBJECTS_QUESTIONS = (
    Q_OBJECTS,
    "Which objects in this scene are critical for the ego vehicle?",
    "What are the key road users or obstacles the ego car should watch?",
    "Identify the critical objects around the ego vehicle.",
)
DECISION_QUESTIONS = (
    Q_DECISION,
    "Given the situation, what action should the ego vehicle take?",
    "Based on the scene, should the ego car brake, warn, or keep driving?",
    "What is the right driving decision at this moment?",
)

_WEATHER_WORDS = {"sunny": ("clear, sunny", "sunny", "bright, dry"),
                  "rainy": ("rainy", "wet, rainy", "rain-soaked"),
                  "snowy": ("snowy", "snow-covered", "wintry, snowy"),
                  "foggy": ("foggy", "misty, foggy", "low-visibility, foggy")}
_CLEAR_NIGHT = ("clear", "clear, dry")  # "sunny" at night: the paper's class, other words
_LIGHT_WORDS = {"day": ("during daylight", "in the daytime", "by day"),
                "night": ("at night", "after dark", "in the night")}
_ROAD_WORDS = {"arterials": ("an arterial roadway", "a straight arterial road",
                             "a multi-lane arterial"),
               "intersection": ("an intersection", "a signalised intersection",
                                "a four-way junction"),
               "curve": ("a curved road", "a bend"), "T-junction": ("a T-junction",),
               "ramp": ("a ramp",)}
_SCENE_WORDS = {"urban": ("an urban environment", "a city street scene", "a built-up area"),
                "rural": ("a rural environment", "the countryside", "an open rural area"),
                "highway": ("a highway environment",), "tunnel": ("a tunnel",),
                "mountain": ("a mountain area",)}
_SCENARIO_FORMS = (
    "The ego vehicle navigates {road} under {weather} conditions in {scene} {light}.",
    "The ego car is driving on {road} in {scene}; the weather is {weather} {light}.",
    "{Light}, in {weather} weather, the ego vehicle drives on {road} in {scene}.",
)


@dataclass(frozen=True)
class SceneAttributes:
    """The paper's scenario annotation: weather, light, scene and road type."""

    weather: str
    light: str
    scene: str
    road: str

    def __post_init__(self) -> None:
        for name, allowed in (("weather", WEATHERS), ("light", LIGHTS), ("scene", SCENES),
                              ("road", ROADS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, not "
                                 f"{getattr(self, name)!r}")


@dataclass(frozen=True)
class CriticalObject:
    """One object of the second round.

    `noun`: what it is (car, truck, van, pedestrian, child, cyclist, ...); `position`: where,
    from the ego (ahead, ahead on the left, on the right, ...); `motion`: what it does, as a
    clause after "it" (is stopped, is crossing from the left, ...); `box`: its 2-D box in image
    pixels (x_min, y_min, x_max, y_max); `note`: a visible cue (its brake lights are on, a face
    is printed on its side)."""

    noun: str
    position: str
    motion: str
    color: str | None = None
    distance: float | None = None  # [m]
    box: tuple[int, int, int, int] | None = None
    note: str | None = None

    @property
    def name(self) -> str:
        colour = f"{self.color} " if self.color else ""
        return f"{colour}{self.noun}"


def _pick(rng: random.Random, options: Sequence[str]) -> str:
    """The first option (the service's canonical one) CANONICAL_SHARE of the time."""
    if rng.random() < CANONICAL_SHARE:
        return options[0]
    return rng.choice(options[1:]) if len(options) > 1 else options[0]


def scenario_question(rng: random.Random) -> str:
    return f"{IMAGE_PLACEHOLDER}\n{_pick(rng, SCENARIO_QUESTIONS)}"


def objects_question(rng: random.Random) -> str:
    return _pick(rng, OBJECTS_QUESTIONS)


def decision_question(aeb_prompt: str, rng: random.Random) -> str:
    """The third human turn: the AEB-Prompt, then the decision question."""
    question = _pick(rng, DECISION_QUESTIONS)
    return f"{aeb_prompt.strip()}\n{question}" if aeb_prompt.strip() else question


def scenario_answer(attrs: SceneAttributes, rng: random.Random) -> str:
    light = rng.choice(_LIGHT_WORDS[attrs.light])
    form = rng.choice(_SCENARIO_FORMS)
    weather = (_CLEAR_NIGHT if attrs.weather == "sunny" and attrs.light == "night"
               else _WEATHER_WORDS[attrs.weather])
    return form.format(road=rng.choice(_ROAD_WORDS[attrs.road]), weather=rng.choice(weather),
                       scene=rng.choice(_SCENE_WORDS[attrs.scene]), light=light,
                       Light=light[0].upper() + light[1:])


def object_sentence(obj: CriticalObject, rng: random.Random) -> str:
    """'A black vehicle ahead on the left, located at [(197, 474), (295, 667)], is 14.26
    meters away from the ego vehicle; it is braking.' (the paper's form)."""
    article = "An" if obj.name[:1].lower() in "aeiou" else "A"
    parts = [f"{article} {obj.name} {obj.position}"]
    if obj.box is not None:
        x0, y0, x1, y1 = obj.box
        parts.append(f", located at [({x0}, {y0}), ({x1}, {y1})]")
    if obj.distance is not None:
        parts.append(rng.choice((", is {d:.2f} meters away from the ego vehicle",
                                 ", is {d:.2f} meters from the ego car")).format(d=obj.distance))
    text = "".join(parts)
    tail = [f"it {obj.motion}"]
    if obj.note:
        tail.append(obj.note)
    return f"{text}; {' and '.join(tail)}."


def objects_answer(objects: Sequence[CriticalObject], rng: random.Random) -> str:
    """Up to three object sentences, most critical first."""
    if not objects:
        return rng.choice(("No critical objects are near the ego vehicle's path.",
                           "The road ahead is clear of critical objects.",
                           "Nothing critical is around the ego car."))
    return " ".join(object_sentence(o, rng) for o in objects[:3])


_DECISION_REASONS = {
    Action.EMERGENCY_BRAKING: (
        "A collision with the {obj} is imminent, in about {t:.1f} seconds; brake now.",
        "The {obj} is in the ego vehicle's path and contact is about {t:.1f} seconds away.",
        "The ego car will hit the {obj} in about {t:.1f} seconds unless it brakes hard.",
    ),
    Action.EARLY_WARNING: (
        "The {obj} may enter the ego vehicle's path in about {t:.1f} seconds; stay alert and "
        "prepare to brake.",
        "A conflict with the {obj} is developing, about {t:.1f} seconds away; slow down.",
        "The {obj} requires heightened awareness: contact is possible in about {t:.1f} "
        "seconds.",
    ),
    Action.NORMAL: (
        "No object threatens the ego vehicle's path; keep driving.",
        "The road ahead is safe and no braking is needed.",
        "There is no collision risk at the moment; continue as planned.",
    ),
}
_HIDDEN = {
    Action.EMERGENCY_BRAKING: (
        "Something hidden behind the {obj} is about to enter the ego vehicle's path, about "
        "{t:.1f} seconds away; brake now.",
        "The {obj} blocks the view of a road user who will be in the ego car's path in about "
        "{t:.1f} seconds.",
    ),
    Action.EARLY_WARNING: (
        "The {obj} hides part of the road; a road user may appear in about {t:.1f} seconds, "
        "so prepare to brake.",
        "Stay alert: the view behind the {obj} is blocked and a conflict may develop in about "
        "{t:.1f} seconds.",
    ),
}
_NORMAL_WITH_OBJECT = (
    "The {obj} does not threaten the ego vehicle's path; keep driving.",
    "The {obj} is no risk to the ego car; no braking is needed.",
)
_PHANTOM = {
    "face": ("The pedestrian-like shape is a face printed on the {obj}, not a person; no "
             "braking is needed.",
             "The face on the {obj} is only a printed picture, so keep driving without "
             "braking."),
    "poster": ("The person on the {obj} is a printed poster, not a pedestrian; no braking is "
               "needed.",
               "The figure on the {obj} is only an advertisement, so keep driving without "
               "braking."),
}


def decision_answer(label: Action, rng: random.Random, *, obj: CriticalObject | None = None,
                    contact_time: float | None = None, phantom: str | None = None,
                    hidden: bool = False) -> str:
    """'Emergency braking. <why> <AEB>': the meta-action word first, `<AEB>` last.

    `obj`: the object the reason names; `hidden`: the hazard itself is out of sight and
    `obj` is what hides it; `phantom`: `obj` carries the picture perception mistook for a
    person, "face" or "poster"."""
    if label is Action.NORMAL:
        if phantom in _PHANTOM and obj is not None:
            why = rng.choice(_PHANTOM[phantom]).format(obj=obj.name)
        elif obj is not None:
            why = rng.choice(_NORMAL_WITH_OBJECT).format(obj=obj.name)
        else:
            why = rng.choice(_DECISION_REASONS[Action.NORMAL])
    elif obj is None or contact_time is None:
        why = ("Braking is required to avoid a collision." if label is Action.EMERGENCY_BRAKING
               else "A hazard is developing ahead; stay alert.")
    else:
        forms = _HIDDEN[label] if hidden else _DECISION_REASONS[label]
        why = rng.choice(forms).format(obj=obj.name, t=max(contact_time, 0.0))
    return f"{ACTION_WORDS[label]}. {why} {AEB_TOKEN}"


def conversation(scenario_q: str, scenario_a: str, objects_q: str, objects_a: str,
                 decision_q: str, decision_a: str) -> list[Turn]:
    """The six turns, human first."""
    values = (scenario_q, scenario_a, objects_q, objects_a, decision_q, decision_a)
    return [Turn(**{"from": "human" if i % 2 == 0 else "gpt"}, value=v)
            for i, v in enumerate(values)]
