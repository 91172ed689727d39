"""The MLLM latency estimate and the time a call is expected to take (gateway.latency)."""

from __future__ import annotations

import pytest

from gateway.latency import LatencyEstimate, expected_in, worth_waiting


def test_nothing_measured_before_a_call_ends() -> None:
    estimate = LatencyEstimate()
    assert estimate.typical() is None and len(estimate) == 0


def test_the_typical_latency_is_a_high_quantile_of_the_window() -> None:
    estimate = LatencyEstimate(window=10, quantile=0.9)
    for ms in (10, 12, 11, 9, 10, 13, 10, 11, 300, 12):
        estimate.answered(ms / 1e3)
    assert estimate.typical() == pytest.approx(0.013)  # the 9th of 10, not the 300
    estimate.answered(0.5)  # two slow ones of the last ten: the quantile sees them
    assert estimate.typical() == pytest.approx(0.3)
    median = LatencyEstimate(window=4, quantile=0.5)
    for s in (3.0, 1.0, 2.0, 4.0):
        median.answered(s)
    assert median.typical() == 2.0


def test_one_slow_first_call_stops_counting_once_a_second_is_in() -> None:
    """A cold connection or the model's first run: the 0.9 quantile of two calls is the
    faster one."""
    estimate = LatencyEstimate(window=16, quantile=0.9)
    estimate.answered(0.11)
    assert estimate.typical() == pytest.approx(0.11)  # all there is
    estimate.answered(0.015)
    assert estimate.typical() == pytest.approx(0.015)
    for _ in range(8):
        estimate.answered(1.21)  # slow from now on: the quantile follows
    assert estimate.typical() == pytest.approx(1.21)


def test_the_window_forgets_old_calls() -> None:
    estimate = LatencyEstimate(window=4, quantile=1.0)
    estimate.answered(1.21)
    for _ in range(4):
        estimate.answered(0.01)
    assert len(estimate) == 4 and estimate.typical() == pytest.approx(0.01)


def test_a_call_that_ran_out_its_deadline_counts_as_at_least_that_long() -> None:
    estimate = LatencyEstimate(window=4, quantile=0.9)
    estimate.unanswered(4.25)
    assert estimate.typical() == 4.25
    estimate.unanswered(4.25)
    estimate.answered(0.01)
    assert estimate.typical() == 4.25


def test_invalid_windows_are_refused() -> None:
    with pytest.raises(ValueError):
        LatencyEstimate(window=0)
    with pytest.raises(ValueError):
        LatencyEstimate(quantile=0.0)


def test_with_nothing_known_a_new_call_is_expected_at_once_and_an_old_one_as_long_again(
        ) -> None:
    assert expected_in(None, age_s=0.0) == 0.0  # so the first call is waited for
    assert expected_in(None, age_s=0.05) == 0.05  # it outlived one request's wait


def test_on_schedule_the_rest_of_the_typical_latency() -> None:
    assert expected_in(1.21, age_s=0.0) == pytest.approx(1.21)
    assert expected_in(1.21, age_s=1.0) == pytest.approx(0.21)
    assert expected_in(0.01, age_s=0.0) == pytest.approx(0.01)


def test_overdue_calls_are_expected_to_take_as_long_again() -> None:
    # typically 10 ms, but this one has run 60 ms: the MLLM just became slow or hung
    assert expected_in(0.01, age_s=0.06) == pytest.approx(0.06)


def test_a_call_still_out_bounds_a_new_one() -> None:
    # nothing answered yet, one call out for 50 ms: a new call takes at least that long
    assert expected_in(None, age_s=0.0, oldest_out_s=0.05) == pytest.approx(0.05)
    # typically 10 ms, and a call out for 80 ms: the MLLM is slower than the window says
    assert expected_in(0.01, age_s=0.0, oldest_out_s=0.08) == pytest.approx(0.08)
    assert expected_in(0.01, age_s=0.0, oldest_out_s=0.005) == pytest.approx(0.01)
    # this call is the oldest: the bound says nothing new about it
    assert expected_in(1.21, age_s=0.5, oldest_out_s=0.5) == pytest.approx(0.71)


def _window(*latencies_s: float) -> LatencyEstimate:
    estimate = LatencyEstimate(window=16, quantile=0.9)
    for s in latencies_s:
        estimate.answered(s)
    return estimate


def test_the_spread_runs_between_the_same_rank_from_either_end() -> None:
    assert LatencyEstimate().spread() == 0.0
    assert _window(0.5, 1.5, 1.0).spread() == 0.0  # the ranks meet: too few to tell
    batching = _window(*(1.0 + 0.05 * k for k in range(16)))  # 1.0 ... 1.75 s
    assert batching.typical() == pytest.approx(1.65)  # the 14th of 16
    assert batching.spread() == pytest.approx(1.65 - 1.10)  # against the 3rd
    low = LatencyEstimate(window=16, quantile=0.3)
    for k in range(16):
        low.answered(1.0 + 0.05 * k)
    assert low.typical() == pytest.approx(1.15)  # the 4th
    assert low.spread() == pytest.approx(1.60 - 1.15)  # against the 13th
    steady = _window(*(1.21 + 0.002 * (k % 10) for k in range(16)))
    assert steady.spread() < 0.02


def test_a_call_of_a_steady_mllm_is_waited_for_just_before_it_lands() -> None:
    """Every call 1.21-1.23 s (a device at a fixed latency): a request 1.2 s into a call,
    45 ms left, waits for it; 1.0 s into it, not (210 ms to go)."""
    steady = _window(*(1.21 + 0.002 * (k % 10) for k in range(16)))
    assert worth_waiting(steady, age_s=1.2, oldest_out_s=1.2, left_s=0.045)
    assert not worth_waiting(steady, age_s=1.0, oldest_out_s=1.0, left_s=0.045)


def test_a_call_near_the_typical_latency_of_a_batching_mllm_is_not_waited_for() -> None:
    """Latencies spread over 0.75 s (calls landing in one batch or the next): the typical
    latency says 30 ms to go, but the spread is far wider than the 45 ms left, so the
    expectation is not to be trusted; with 1 s left it would be."""
    batching = _window(*(1.0 + 0.05 * k for k in range(16)))
    assert expected_in(batching.typical(), age_s=1.62) == pytest.approx(0.03)
    assert not worth_waiting(batching, age_s=1.62, oldest_out_s=1.62, left_s=0.045)
    assert worth_waiting(batching, age_s=1.62, oldest_out_s=1.62, left_s=1.0)


def test_the_spread_is_held_to_the_time_left() -> None:
    """The same expectation (10 ms to go) over latencies 40 ms or 50 ms apart: with 45 ms
    left the first is waited for, the second not."""
    for apart_s, waits in ((0.040, True), (0.050, False)):
        window = _window(*[1.2] * 8, *[1.2 + apart_s] * 8)
        assert window.spread() == pytest.approx(apart_s)
        age = window.typical() - 0.01
        assert worth_waiting(window, age_s=age, oldest_out_s=age, left_s=0.045) is waits


def test_a_fast_mllm_is_waited_for_and_nothing_measured_is_too_at_first() -> None:
    assert worth_waiting(_window(*[0.01] * 8), age_s=0.0, oldest_out_s=0.0, left_s=0.045)
    assert worth_waiting(LatencyEstimate(), age_s=0.0, oldest_out_s=0.0, left_s=0.045)
    assert not worth_waiting(LatencyEstimate(), age_s=0.05, oldest_out_s=0.05, left_s=0.045)
    assert not worth_waiting(_window(*[0.01] * 8), age_s=0.0, oldest_out_s=0.0, left_s=0.0)
