"""The AEB-Prompt's wording: category, colour or label, relative position, time, decision."""

from __future__ import annotations

import pytest

from proto import Action, Agent, AgentAttributes, Ego, Reason
from services.rule_aeb.prompt import aeb_prompt, describe_agent, relative_position

EGO = Ego(speed=10.0)


def _agent(x: float, y: float, category: str = "vehicle", **attributes: str) -> Agent:
    return Agent(id="a", category=category, x=x, y=y, heading=0.0, length=4.5, width=1.8,
                 attributes=AgentAttributes(**attributes) if attributes else None)


@pytest.mark.parametrize(("x", "y", "words"), [
    (20.0, 0.0, "ahead"),
    (20.0, -5.0, "ahead"),
    (5.0, 6.0, "ahead on the left"),
    (5.0, -6.0, "ahead on the right"),
    (0.0, 3.5, "on the left"),
    (0.5, -3.5, "on the right"),
    (-6.0, 4.0, "behind on the left"),
    (-6.0, -4.0, "behind on the right"),
    (-20.0, 0.5, "behind"),
])
def test_relative_position_sectors(x: float, y: float, words: str) -> None:
    assert relative_position(EGO, _agent(x, y)) == words


def test_relative_position_is_in_the_ego_frame() -> None:
    turned = Ego(speed=5.0, x=10.0, y=10.0, heading=1.5707963)  # facing +y
    assert relative_position(turned, _agent(10.0, 30.0)) == "ahead"
    assert relative_position(turned, _agent(5.0, 10.0)) == "on the left"


def test_description_uses_colour_and_label() -> None:
    assert describe_agent(EGO, _agent(0, 3.5, color="black")) == "the black vehicle on the left"
    assert describe_agent(EGO, _agent(9, 0, label="truck", color="white")) == \
        "the white truck ahead"
    assert describe_agent(EGO, _agent(9, 0, category="static")) == "the obstacle ahead"
    assert describe_agent(EGO, _agent(9, 0, category="cyclist")) == "the cyclist ahead"


def test_the_papers_example_sentence() -> None:
    reason = Reason(rule="collision", agent_id="a", step_time=1.2, infraction_time=1.2)
    text = aeb_prompt(Action.EMERGENCY_BRAKING, reason, EGO, _agent(0.0, 3.5, color="black"), 3.0)
    assert text == ("Initial decision: A collision with the black vehicle on the left is "
                    "expected in 1.2 seconds, and I decide to brake.")


def test_warning_and_no_brake_wordings() -> None:
    reason = Reason(rule="ttc", agent_id="a", step_time=1.0, infraction_time=2.64, ttc=1.6)
    warn = aeb_prompt(Action.EARLY_WARNING, reason, EGO, _agent(20.0, 0.0, "pedestrian"), 3.0)
    assert warn == ("Initial decision: A collision with the pedestrian ahead is possible in "
                    "2.6 seconds, and I decide to give an early warning.")
    calm = aeb_prompt(Action.NORMAL, Reason(rule="none"), EGO, None, 3.0)
    assert calm == ("Initial decision: No collision is expected within the next 3.0 seconds, "
                    "and I decide not to brake.")
