"""Aggregation (percentiles, budgets, answer counts), the knee of a sweep, the services'
metrics and processes, and the report that carries them."""

from __future__ import annotations

import json
import os
import socket

import pytest

from bench.loadtest.knee import find_knee
from bench.loadtest.procstat import listening_pid, sample
from bench.loadtest.report import render_json, render_markdown
from bench.loadtest.scrape import counter_deltas, gauge_stats, histogram_deltas, parse
from bench.loadtest.stats import RunStats


def _stats(latencies_ms: list[float], budget_ms: float = 50.0) -> RunStats:
    stats = RunStats(budget_ms, ("hazard", "clear"))
    for i, ms in enumerate(latencies_ms):
        stats.answer("hazard" if i % 2 else "clear", ms / 1e3, 0.0, "rule", None, None)
    return stats


def test_percentiles_per_kind_and_over_all() -> None:
    stats = _stats([float(v) for v in range(1, 1001)])  # 1..1000 ms
    summary = stats.summary()
    lat = summary["all"]["latency_ms"]
    assert lat["count"] == 1000
    for key, expected in (("p50", 500), ("p90", 900), ("p99", 990), ("p99_9", 999),
                          ("max", 1000)):
        assert lat[key] == pytest.approx(expected, rel=2e-3), key
    assert summary["hazard"]["latency_ms"]["count"] == summary["clear"]["latency_ms"][
        "count"] == 500
    assert summary["hazard"]["latency_ms"]["max"] == pytest.approx(1000, rel=2e-3)
    assert summary["clear"]["latency_ms"]["max"] == pytest.approx(999, rel=2e-3)


def test_budget_and_late_thresholds() -> None:
    s = _stats([49.0, 50.0, 55.0, 60.0, 61.0, 500.0]).kinds["all"]
    assert s.over_budget == 4  # 55, 60, 61, 500
    assert s.late == 2  # past 50 + 10 ms: 61, 500


def test_answers_are_counted_by_whatever_the_gateway_says() -> None:
    stats = RunStats(50.0, ("hazard", "clear"))
    stats.answer("hazard", 0.01, 0.0, "mllm_cached", "mllm_pending", "tiny [profile x]")
    stats.answer("hazard", 0.01, 0.0, "rule", None, None)
    stats.answer("clear", 0.01, 0.0, "rule", "some_future_reason", None)
    stats.failure("clear", "http_503")
    summary = stats.summary()
    assert summary["hazard"]["sources"] == {"mllm_cached": 1, "rule": 1}
    assert summary["hazard"]["fallback_reasons"] == {"mllm_pending": 1, "none": 1}
    assert summary["all"]["fallback_reasons"]["some_future_reason"] == 1
    assert summary["all"]["errors"] == {"http_503": 1}
    assert summary["all"]["latency_ms"]["count"] == 3
    assert summary["hazard"]["mllm_models"] == {"tiny [profile x]": 1}


def _point(p99: float | None, late: int = 0, errors: dict | None = None) -> dict:
    return {"latency_ms": {"p99": p99}, "late": late, "errors": errors or {}}


def test_the_knee_is_the_last_count_held_before_the_first_that_broke() -> None:
    points = {5: _point(8.0), 10: _point(12.0), 20: _point(49.0), 40: _point(70.0)}
    assert find_knee(points, 50.0)["streams"] == 20
    points[20] = _point(30.0, late=1)  # p99 within budget, but one answer too late
    knee = find_knee(points, 50.0)
    assert knee["streams"] == 10 and knee["held"] == [5, 10]
    points[10] = _point(9.0, errors={"no_answer": 1})
    points[40] = _point(20.0)  # holding again above a broken count is not the knee
    knee = find_knee(points, 50.0)
    assert knee["streams"] == 5 and knee["held"] == [5, 40]
    assert find_knee({5: _point(51.0)}, 50.0)["streams"] is None
    assert find_knee({5: _point(None)}, 50.0)["streams"] is None


BEFORE = """# TYPE dual_aeb_gateway_fallbacks_total counter
dual_aeb_gateway_fallbacks_total{reason="mllm_timeout"} 2.0
# TYPE dual_aeb_mllm_batch_size histogram
dual_aeb_mllm_batch_size_bucket{le="1.0",mode="decision"} 4.0
dual_aeb_mllm_batch_size_bucket{le="2.0",mode="decision"} 4.0
dual_aeb_mllm_batch_size_bucket{le="+Inf",mode="decision"} 4.0
dual_aeb_mllm_batch_size_count{mode="decision"} 4.0
dual_aeb_mllm_batch_size_sum{mode="decision"} 4.0
# TYPE dual_aeb_mllm_queue_depth gauge
dual_aeb_mllm_queue_depth 0.0
"""
AFTER = """# TYPE dual_aeb_gateway_fallbacks_total counter
dual_aeb_gateway_fallbacks_total{reason="mllm_timeout"} 5.0
dual_aeb_gateway_fallbacks_total{reason="mllm_saturated"} 7.0
# TYPE dual_aeb_mllm_batch_size histogram
dual_aeb_mllm_batch_size_bucket{le="1.0",mode="decision"} 6.0
dual_aeb_mllm_batch_size_bucket{le="2.0",mode="decision"} 9.0
dual_aeb_mllm_batch_size_bucket{le="+Inf",mode="decision"} 9.0
dual_aeb_mllm_batch_size_count{mode="decision"} 9.0
dual_aeb_mllm_batch_size_sum{mode="decision"} 12.0
# TYPE dual_aeb_mllm_queue_depth gauge
dual_aeb_mllm_queue_depth 3.0
"""


def test_metrics_deltas_over_the_run_whatever_their_labels() -> None:
    before, after = parse(BEFORE), parse(AFTER)
    assert counter_deltas(before, after) == {
        "dual_aeb_gateway_fallbacks_total{reason=mllm_saturated}": 7.0,
        "dual_aeb_gateway_fallbacks_total{reason=mllm_timeout}": 3.0}
    batch = histogram_deltas(before, after)["dual_aeb_mllm_batch_size{mode=decision}"]
    assert batch["count"] == 5 and batch["mean"] == pytest.approx(8 / 5)
    assert batch["buckets"] == {"1": 2, "2": 3}
    assert gauge_stats([before, after, parse(AFTER.replace(" 3.0", " 1.0"))])[
        "dual_aeb_mllm_queue_depth"] == {"max": 3.0, "mean": round(4 / 3, 3), "samples": 3}


def test_the_process_behind_a_local_port() -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        assert listening_pid(sock.getsockname()[1]) == os.getpid()
    got = sample(os.getpid())
    assert got is not None and got.cpu_s > 0 and got.rss_bytes > 10 * 2**20


def _report(profile: dict | None, counts: list[int]) -> dict:
    runs = []
    for n in counts:
        stats = _stats([10.0 * n, 20.0 * n, 5.0])
        runs.append({"run_id": f"r-{n}", "streams": n, "offered_rps": 20.0 * n,
                     "kinds": stats.summary(), "warmup": stats.summary()["all"],
                     "services": {"gateway": {"scraped": True, "counters": {
                         "dual_aeb_gateway_over_budget_total": 0.0}, "histograms": {},
                         "gauges": {}, "process": {"source": "proc", "cpu_cores": 0.5,
                                                   "cpu_s": 1.0, "rss_mb_max": 80.0}}}})
    points = {r["streams"]: r["kinds"]["all"] for r in runs}
    return {"created": "today", "machine": {"description": "a test box"},
            "target": {"gateway": "http://gw", "stack": "external", "mllm_service": "embedded"},
            "profile": profile, "detected_profiles": [],
            "config": {"hz": 20.0, "arrivals": "fixed", "duration_s": 30.0, "warmup_s": 2.0,
                       "budget_ms": 50.0, "hazard_share": 0.33, "frame_size": 96,
                       "frame_hz": 5.0, "seed": 0},
            "runs": runs, "knee": find_knee(points, 50.0) if len(counts) > 1 else None}


def test_the_report_names_a_profile_as_a_profile_and_shows_the_knee() -> None:
    from bench.loadtest.profile import PROFILES

    p = PROFILES["orin-trt"]
    profile = {"name": p.name, "device": p.device, "decision_s": p.decision_s,
               "full_s": p.full_s, "label": p.label()}
    report = _report(profile, [1, 2, 4])
    md = render_markdown(report)
    assert "latency profile orin-trt" in md and "not a measurement of that device" in md
    assert "| 2 | 40 | all | 3 |" in md
    assert "Most streams held: **2**" in md  # 4 streams: p99 80 ms
    assert "embedded + profile orin-trt" in md
    assert json.loads(render_json(report))["knee"]["streams"] == 2
    plain = render_markdown(_report(None, [3]))
    assert "profile" not in plain.lower() and "Knee" not in plain


def test_the_plot_is_written(tmp_path) -> None:
    from bench.loadtest.plot import plot_latency_vs_load

    path = plot_latency_vs_load(_report(None, [1, 2, 4]), tmp_path / "p.png")
    assert path.read_bytes().startswith(b"\x89PNG")
