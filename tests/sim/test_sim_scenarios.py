"""Scenarios are real tests: every Euro NCAP target is hit without AEB, the AD stack alone
collides in most, the rule AEB avoids the low-speed stationary targets, runs reproduce."""

from __future__ import annotations

import pytest

from sim.deciders import RuleDecider
from sim.metrics import scenario_metrics, summarize
from sim.runner import RunnerConfig, run_scenario
from sim.scenarios import free_suite, ncap_suite, paper_suite, suite
from sim.scenarios.ncap import overlap_offset

NCAP = ncap_suite()


@pytest.fixture(scope="module")
def none_rows() -> list[dict]:
    return [scenario_metrics(run_scenario(sc, None, config_name="none")) for sc in NCAP]


@pytest.fixture(scope="module")
def rule_rows() -> list[dict]:
    dec = RuleDecider()
    return [scenario_metrics(run_scenario(sc, dec, config_name="rule")) for sc in NCAP]


@pytest.mark.parametrize("full", [False, True])
def test_every_ncap_target_is_hit_holding_the_test_speed(full: bool) -> None:
    cfg = RunnerConfig(open_loop=True)
    missed = [sc.name for sc in ncap_suite(full=full)
              if run_scenario(sc, None, cfg).collision is None]
    assert not missed, f"these would not be hit at constant speed: {missed}"


def test_suite_sizes_and_names_unique() -> None:
    assert len(NCAP) >= 20
    everything = suite("all")
    assert len({s.name for s in everything}) == len(everything)
    assert {s.family for s in NCAP} == {"CCRs", "CCRm", "CCRb", "CPNA", "CPNCO", "CPFA",
                                        "CPLA", "CBLA"}
    assert all(s.blind_spot for s in everything)


def test_overlap_offset_matches_the_protocol_formula() -> None:
    assert overlap_offset(50) == pytest.approx(1.712 / 2)
    assert overlap_offset(-50) == pytest.approx(-1.712 / 2)
    assert overlap_offset(100) == pytest.approx(1.712 / 2 - 1.9 / 2)


def test_without_aeb_at_least_half_collide(none_rows: list[dict]) -> None:
    s = summarize(none_rows)
    assert s["collision_rate"] >= 0.5, s
    ccrs = [r for r in none_rows if r["family"] == "CCRs"]
    assert all(r["collided"] for r in ccrs)  # stationary targets are the planner's blind spot


def test_rule_aeb_at_least_halves_the_collision_rate(none_rows, rule_rows) -> None:
    assert summarize(rule_rows)["collision_rate"] <= 0.5 * summarize(none_rows)["collision_rate"]


def test_rule_aeb_avoids_ccrs_at_low_speed(rule_rows: list[dict]) -> None:
    low = [r for r in rule_rows if r["family"] == "CCRs" and r["test_speed_kmh"] <= 30]
    assert len(low) >= 6
    assert not any(r["collided"] for r in low)
    assert all(r["ncap_colour"] == "green" for r in low)


def test_runs_reproduce_with_their_seed() -> None:
    sc = next(s for s in NCAP if s.name == "CPNCO-50-40kmh")
    a, b = run_scenario(sc, RuleDecider()), run_scenario(sc, RuleDecider())
    assert [d.action for d in a.decisions] == [d.action for d in b.decisions]
    assert a.speed == b.speed


def test_hazard_free_drives_do_not_collide_without_aeb() -> None:
    for sc in free_suite():
        log = run_scenario(sc, None)
        assert log.collision is None, sc.name
        assert log.end_reason == "route_completed", (sc.name, log.end_reason)


def test_paper_cases() -> None:
    cases = {s.name: s for s in paper_suite()}
    occluded = cases["paper-occluded-pedestrian-50kmh"]
    assert run_scenario(occluded, None).collision is not None
    truck = cases["paper-face-truck-60kmh-truck30"]
    assert scenario_metrics(run_scenario(truck, None))["emergency_brakes"] == 0
    rule = scenario_metrics(run_scenario(truck, RuleDecider(), config_name="rule"))
    assert rule["needless_brakes"] >= 1  # the printed face, seen as a pedestrian
