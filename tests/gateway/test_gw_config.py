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
    assert settings.arbitration.allow_deescalation is False and settings.mllm_mode == "signal"
    assert settings.mllm_urls == ()
    assert settings.arbitration.allow_deescalation is False


def test_every_setting_is_a_flag_and_documented() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    flags = {a.dest for a in parser._actions}
    docs = (REPO / "docs" / "gateway.md").read_text()
    fields = dict(GatewaySettings.model_fields)
    for nested in ("connections", "limits", "arbitration"):  # flags without a prefix
        fields.update(fields.pop(nested).annotation.model_fields)
    for name, field in fields.items():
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


def test_an_https_upstream_needs_the_httpx_client() -> None:
    with pytest.raises(ValidationError, match="mllm_client"):
        GatewaySettings(mllm_urls=("http://a:8102", "https://b:8102"))
    with pytest.raises(ValidationError, match="rule_client"):
        GatewaySettings(rule_url="https://rule:8101")
    both = GatewaySettings(rule_url="https://rule:8101", rule_client="httpx",
                           mllm_urls=("https://b:8102",), mllm_client="httpx")
    assert both.mllm_urls == ("https://b:8102",)


def test_window_spacing() -> None:
    assert GatewaySettings().window_spacing_s == pytest.approx(0.4)
    assert GatewaySettings(window_frames=1).window_spacing_s == 1.6


def test_the_brake_threshold_is_one_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    """Default 0.5, the environment, the flag; the arbitration reads the same value."""
    assert GatewaySettings().arbitration.brake_threshold == 0.5
    monkeypatch.setenv("DUAL_AEB_GATEWAY_BRAKE_THRESHOLD", "0.6")
    assert parse().arbitration.brake_threshold == 0.6
    assert parse("--brake-threshold", "0.7").arbitration.brake_threshold == 0.7


TWO = ("http://127.0.0.1:8102", "http://127.0.0.1:8103")


@pytest.fixture
def no_url_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for name in ("DUAL_AEB_GATEWAY_MLLM_URLS", "DUAL_AEB_GATEWAY_MLLM_URL"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_mllm_replicas_from_flags(no_url_env: pytest.MonkeyPatch) -> None:
    assert parse().mllm_urls == ("http://127.0.0.1:8102",)  # the default: one replica
    assert parse("--mllm-url", TWO[0], "--mllm-url", TWO[1]).mllm_urls == TWO
    assert parse("--mllm-urls", TWO[0], "--mllm-url", TWO[1] + "/").mllm_urls == TWO
    assert parse("--mllm-url", ",".join(TWO)).mllm_urls == TWO
    assert parse("--mllm-url", "").mllm_urls == ()  # `dual-aeb up --no-mllm`
    no_url_env.setenv("DUAL_AEB_GATEWAY_MLLM_URLS", ",".join(TWO))
    assert parse("--mllm-url", TWO[1]).mllm_urls == TWO[1:]  # flags win over the environment


@pytest.mark.parametrize("name", ["DUAL_AEB_GATEWAY_MLLM_URLS", "DUAL_AEB_GATEWAY_MLLM_URL"])
@pytest.mark.parametrize(("value", "urls"), [
    (TWO[0], TWO[:1]),
    (f"{TWO[0]}, {TWO[1]}", TWO),
    (f'["{TWO[0]}", "{TWO[1]}"]', TWO),
    ("", ()),
])
def test_mllm_replicas_from_the_environment(no_url_env: pytest.MonkeyPatch, name: str,
                                            value: str, urls: tuple[str, ...]) -> None:
    no_url_env.setenv(name, value)
    assert GatewaySettings().mllm_urls == urls


def test_the_old_single_url_forms_still_work(no_url_env: pytest.MonkeyPatch) -> None:
    assert GatewaySettings(mllm_url=TWO[0]).mllm_urls == TWO[:1]
    assert GatewaySettings(mllm_url=None).mllm_urls == ()
    assert GatewaySettings(mllm_url="").mllm_urls == ()
    assert GatewaySettings(mllm_urls=list(TWO)).mllm_urls == TWO
    with pytest.raises(TypeError, match="not both"):
        GatewaySettings(mllm_url=TWO[0], mllm_urls=TWO)
    # both variables: the list wins when they agree, else it is refused as ambiguous
    no_url_env.setenv("DUAL_AEB_GATEWAY_MLLM_URL", TWO[0])
    no_url_env.setenv("DUAL_AEB_GATEWAY_MLLM_URLS", TWO[0])
    assert GatewaySettings().mllm_urls == TWO[:1]
    no_url_env.setenv("DUAL_AEB_GATEWAY_MLLM_URLS", ",".join(TWO))
    with pytest.raises(ValueError, match="both set"):
        GatewaySettings()


@pytest.mark.parametrize("bad", ["ftp://host:1", "127.0.0.1:8102", "http://", f"{TWO[0]},{TWO[0]}/",
                                 "[1, 2]", "[not json"])
def test_bad_replica_lists_are_refused_naming_the_field(no_url_env: pytest.MonkeyPatch,
                                                        bad: str) -> None:
    with pytest.raises(ValidationError, match="mllm_urls"):
        GatewaySettings(mllm_urls=bad)


def test_arbitration_is_nested_with_the_flat_names_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    """One convention (nested, `__` in the environment) and the names scripts use."""
    monkeypatch.setenv("DUAL_AEB_GATEWAY_HARD_BRAKE_FLOOR_S", "2.0")  # the flat alias
    assert GatewaySettings().arbitration.hard_brake_floor_s == 2.0
    monkeypatch.setenv("DUAL_AEB_GATEWAY_ARBITRATION__HARD_BRAKE_FLOOR_S", "1.5")  # wins
    assert GatewaySettings().arbitration.hard_brake_floor_s == 1.5
    assert parse("--hard-brake-floor-s", "0").arbitration.hard_brake_floor_s == 0.0  # flag wins
    given = GatewaySettings(brake_threshold=0.7, mllm_fresh_s=2.0)  # keywords, flat
    assert (given.arbitration.brake_threshold, given.arbitration.mllm_fresh_s) == (0.7, 2.0)
    with pytest.raises(ValidationError, match="rule_signal_warning"):
        GatewaySettings(rule_signal_warning=0.6)  # at the 0.5 threshold: brake and signal split
