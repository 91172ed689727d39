"""Streams and send times: rates, phases, kinds, unique ids, seeded repeatability."""

from __future__ import annotations

import numpy as np
import pytest

from bench.loadtest.schedule import hazard_flags, make_streams, new_run_id, send_times


def test_fixed_arrivals_keep_the_rate_at_a_phase_of_their_own() -> None:
    times = send_times(8, hz=20.0, duration_s=3.0, arrivals="fixed", seed=1)
    offsets = []
    for t in times:
        assert np.allclose(np.diff(t), 0.05)
        assert 0.0 <= t[0] < 0.05 and t[-1] < 3.0
        assert len(t) in (59, 60)
        offsets.append(t[0])
    assert len(set(np.round(offsets, 9))) == 8  # no two streams fire together


def test_poisson_arrivals_have_the_mean_rate_and_irregular_gaps() -> None:
    times = send_times(4, hz=20.0, duration_s=50.0, arrivals="poisson", seed=3)
    rates = [len(t) / 50.0 for t in times]
    assert all(17.0 < r < 23.0 for r in rates), rates
    gaps = np.diff(times[0])
    assert (gaps > 0).all() and gaps.std() > 0.5 * gaps.mean()  # exponential: std = mean
    assert all(t[-1] < 50.0 and (np.diff(t) >= 0).all() for t in times)


@pytest.mark.parametrize("arrivals", ["fixed", "poisson"])
def test_one_seed_gives_one_schedule_and_a_stream_keeps_its_own(arrivals: str) -> None:
    a = send_times(5, 10.0, 4.0, arrivals, seed=7)
    b = send_times(5, 10.0, 4.0, arrivals, seed=7)
    more = send_times(9, 10.0, 4.0, arrivals, seed=7)
    other = send_times(5, 10.0, 4.0, arrivals, seed=8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert all(np.array_equal(x, y) for x, y in zip(a, more[:5], strict=True))
    assert not np.array_equal(a[0], other[0])


def test_hazard_flags_spread_the_share_and_do_not_depend_on_the_count() -> None:
    flags = hazard_flags(20, 0.33)
    assert sum(flags) == 7 and flags[:4] == [True, False, False, True]
    assert hazard_flags(5, 0.33) == flags[:5]
    assert sum(hazard_flags(2, 0.33)) == 1  # two streams: one of each kind
    assert not any(hazard_flags(6, 0.0)) and all(hazard_flags(6, 1.0))
    assert sum(hazard_flags(10, 0.5)) == 5
    with pytest.raises(ValueError):
        hazard_flags(3, 1.5)


def test_stream_ids_are_unique_to_each_run() -> None:
    run_a, run_b = new_run_id(), new_run_id()
    assert run_a != run_b
    a = make_streams(12, run_a, hazard_share=0.33, layouts=2, cycle_s=5.0, seed=0)
    b = make_streams(12, run_b, hazard_share=0.33, layouts=2, cycle_s=5.0, seed=0)
    ids_a, ids_b = {s.id for s in a}, {s.id for s in b}
    assert len(ids_a) == 12 and not ids_a & ids_b
    assert a[3].id == f"lt-{run_a}-3"
    assert [s.phase_s for s in a] == [s.phase_s for s in b]  # seeded, the id aside
    assert all(0.0 <= s.phase_s < 5.0 for s in a)
    hazards = [s for s in a if s.kind == "hazard"]
    assert [s.layout for s in hazards] == [0, 1, 0, 1]  # the kind's layouts in turn
