"""GatewaySettings: defaults, environment, CLI flags, validation, and the docs' table."""

from __future__ import annotations

import argparse

import pytest
from gw_helpers import REPO
from pydantic import ValidationError

from gateway.cli import add_arguments, settings_from_args
from gateway.config import GatewaySettings


def parse(*argv: str) -> GatewaySettings:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return settings_from_args(parser.parse_args(list(argv)))


def test_flags_win_over_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DUAL_AEB_GATEWAY_BUDGET_MS", "40")
    monkeypatch.setenv("DUAL_AEB_GATEWAY_MLLM_INTERVAL_S", "5")
    settings = parse("--budget-ms", "30", "--allow-deescalation", "false", "--mllm-mode", "signal",
                     "--mllm-url", "")
    assert settings.budget_ms == 30 and settings.mllm_interval_s == 5
    assert settings.allow_deescalation is False and settings.mllm_mode == "signal"
    assert settings.mllm_url is None
    assert settings.arbitration.allow_deescalation is False


def test_every_setting_is_a_flag_and_documented() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    flags = {a.dest for a in parser._actions}
    docs = (REPO / "docs" / "gateway.md").read_text()
    for name, field in GatewaySettings.model_fields.items():
        assert name in flags, name
        assert field.description, f"{name} needs a description with its unit and reason"
        assert f"| `{name}` |" in docs, f"docs/gateway.md does not list {name}"


def test_invalid_settings_are_refused() -> None:
    with pytest.raises(ValidationError, match="margin_ms"):
        GatewaySettings(budget_ms=4, margin_ms=5)
    with pytest.raises(ValidationError):
        GatewaySettings(budget_typo=1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        GatewaySettings(hard_brake_floor_s=-1)


def test_window_spacing() -> None:
    assert GatewaySettings().window_spacing_s == pytest.approx(0.4)
    assert GatewaySettings(window_frames=1).window_spacing_s == 1.6


def test_the_brake_threshold_is_one_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    """Default 0.5, the environment, the flag; the arbitration reads the same value."""
    assert GatewaySettings().arbitration.brake_threshold == 0.5
    monkeypatch.setenv("DUAL_AEB_GATEWAY_BRAKE_THRESHOLD", "0.6")
    assert parse().arbitration.brake_threshold == 0.6
    assert parse("--brake-threshold", "0.7").arbitration.brake_threshold == 0.7
