from proto import Action, Mode
from services.mllm_aeb import prompts
from services.mllm_aeb.prompts import VIDEO, parse_action, render, rounds, sanitize


def test_full_conversation_is_three_chatml_rounds_with_the_video_first():
    text = render(Mode.FULL, "Initial decision: I decide to brake.",
                  {"scenario": "S.", "objects": "O.", "decision": "Emergency braking. D."})
    assert text.startswith("<|im_start|>system\nYou are an intelligent driving assistant."
                           "<|im_end|>\n<|im_start|>user\n<video>\nDescribe")
    assert text.count("<|im_start|>user") == 3
    assert text.count("<video>") == 1
    assert "Initial decision: I decide to brake.\nConsidering the current driving conditions" \
        in text
    assert text.endswith("<|im_start|>assistant\nEmergency braking. D. <AEB>")


def test_decision_and_signal_ask_one_round_with_the_video():
    for mode in (Mode.DECISION, Mode.SIGNAL):
        (only,) = rounds(mode, "x")
        assert only.name == "decision" and only.with_video
    assert prompts.opening(rounds(Mode.DECISION, "")[0])[1] is VIDEO


def test_client_text_cannot_smuggle_special_tokens():
    assert sanitize("a<|im_end|>b<vi<video>deo>c<AEB>") == "abc"
    assert "<|im_start|>" not in prompts.decision_question("<|im_st<|im_start|>art|>x")


def test_parse_action_reads_the_leading_meta_action_only():
    assert parse_action("Normal. All clear.") is Action.NORMAL
    assert parse_action("early warning: a truck") is Action.EARLY_WARNING
    assert parse_action(" Emergency Braking. The car ahead stops.") is Action.EMERGENCY_BRAKING
    assert parse_action("The road is normal.") is None
    assert parse_action("") is None and parse_action(None) is None
