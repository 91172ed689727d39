"""The QA templates: the meta-action first, <AEB> last, phantoms named for what they are."""

from __future__ import annotations

import random

import pytest

from proto import Action
from services.mllm_aeb.prompts import ACTION_WORDS, AEB_TOKEN, parse_action
from training.data import qa

TRUCK = qa.CriticalObject("truck", "ahead on the left", "is driving ahead in the same direction",
                          color="white", distance=12.3, box=(10, 20, 30, 40),
                          note="a face is printed on its side")


@pytest.mark.parametrize("label", list(Action))
def test_decision_answers_parse_back_to_their_label(label: Action) -> None:
    for seed in range(20):
        answer = qa.decision_answer(label, random.Random(seed), obj=TRUCK, contact_time=1.2)
        assert answer.startswith(ACTION_WORDS[label] + ". ") and answer.endswith(AEB_TOKEN)
        assert parse_action(answer) is label


def test_phantoms_are_named_by_their_kind() -> None:
    faces = {qa.decision_answer(Action.NORMAL, random.Random(s), obj=TRUCK, phantom="face")
             for s in range(20)}
    posters = {qa.decision_answer(Action.NORMAL, random.Random(s), obj=TRUCK, phantom="poster")
               for s in range(20)}
    assert all("face" in a for a in faces)
    assert all("poster" in a or "advertisement" in a for a in posters)
    assert not any("face" in a for a in posters)


def test_object_sentence_has_the_papers_parts() -> None:
    text = qa.object_sentence(TRUCK, random.Random(0))
    assert text.startswith("A white truck ahead on the left, located at [(10, 20), (30, 40)]")
    assert "12.30 meters" in text and "face is printed" in text
    orange = qa.CriticalObject("van", "ahead", "is stopped", color="orange")
    assert qa.object_sentence(orange, random.Random(0)).startswith("An orange van ahead")


def test_scene_attributes_are_checked() -> None:
    with pytest.raises(ValueError, match="weather"):
        qa.SceneAttributes("cloudy", "day", "urban", "arterials")
    night = qa.scenario_answer(qa.SceneAttributes("sunny", "night", "urban", "arterials"),
                               random.Random(3))
    assert "sunny" not in night
