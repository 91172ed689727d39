"""Aggregation (percentiles, budgets, answer counts), the knee of a sweep, the services'
metrics and processes, the machine's CPU beside the late answers, and the report that
carries them."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from bench.loadtest import hoststat
from bench.loadtest.hoststat import HostSample, host_summary, parse_cpu_line
from bench.loadtest.knee import find_knee
from bench.loadtest.procstat import listening_pid, sample
from bench.loadtest.report import render_json, render_markdown
from bench.loadtest.scrape import counter_deltas, gauge_stats, histogram_deltas, parse
from bench.loadtest.stats import Latency, RunStats, stream_tails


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


def test_values_recorded_after_a_read_are_in_the_next() -> None:
    latency = Latency()
    for ms in (1.0, 2.0, 3.0):
        latency.record(ms / 1e3)
    assert latency.count == 3 and latency.max_ms == pytest.approx(3.0, rel=2e-3)
    latency.record(0.5)  # 500 ms, after the histogram was read
    assert latency.count == 4 and latency.max_ms == pytest.approx(500.0, rel=2e-3)
    assert latency.summary()["mean"] == pytest.approx((1 + 2 + 3 + 500) / 4)


def test_each_stream_has_its_own_tail_by_nearest_rank() -> None:
    stats = RunStats(50.0, ("hazard", "clear"))
    for i in range(1, 201):  # stream a: 1..200 ms; stream b: 5 ms 100 times
        stats.answer("clear", i / 1e3, 0.0, "rule", None, None, stream="a")
        if i <= 100:
            stats.answer("hazard", 0.005, 0.0, "rule", None, None, stream="b")
    stats.answer("clear", 0.5, 0.0, "rule", None, None)  # no stream named: in no tail
    tails = stream_tails(stats.by_stream)
    assert tails["a"] == {"answers": 200, "p50": 100.0, "p99": 198.0, "max": 200.0}
    assert tails["b"] == {"answers": 100, "p50": 5.0, "p99": 5.0, "max": 5.0}
    assert stats.kinds["all"].latency.count == 301


def test_the_report_names_the_streams_with_the_highest_tails() -> None:
    report = _report(None, [3])
    report["runs"][0]["by_stream"] = [
        {"stream": 0, "kind": "hazard", "phase_ms": 44.7, "answers": 10, "p50": 3.0,
         "p99": 15.4, "max": 16.0},
        {"stream": 1, "kind": "clear", "phase_ms": 1.9, "answers": 10, "p50": 2.0,
         "p99": 8.1, "max": 9.0},
        {"stream": 2, "kind": "clear", "phase_ms": None, "answers": 10, "p50": 2.5,
         "p99": 11.2, "max": 12.0},
        {"stream": 3, "kind": "clear", "phase_ms": None, "answers": 0, "p50": None,
         "p99": None, "max": None}]
    md = render_markdown(report)
    assert ("- 3 streams: p99 by stream 8.10-15.40 (median 11.20); the highest: stream 0 "
            "(hazard, phase 44.7 ms) 15.40, stream 2 (clear) 11.20, stream 1 (clear, phase "
            "1.9 ms) 8.10.") in md
    assert "Each stream's own p99" not in render_markdown(_report(None, [3]))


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


def test_a_process_sample_counts_its_live_children() -> None:
    """A server's worker processes (the gateway's prepare workers) are part of its CPU."""
    busy = ("import sys, time\nend = time.process_time() + 0.5\n"
            "while time.process_time() < end: pass\nprint('done', flush=True)\nsys.stdin.read()")
    before = sample(os.getpid())
    child = subprocess.Popen([sys.executable, "-c", busy], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "done"
        after = sample(os.getpid())
        assert before is not None and after is not None
        # the child's 0.5 s are there although this process has not waited for it (this
        # one was blocked reading meanwhile), unless children are left out
        assert after.cpu_s - before.cpu_s >= 0.4
        alone = sample(os.getpid(), children=False)
        assert alone is not None and alone.cpu_s < after.cpu_s - 0.4
    finally:
        child.communicate("")


def test_the_gateways_own_time_is_kept_beside_the_latency() -> None:
    stats = RunStats(50.0, ("hazard", "clear"))
    for i in range(1, 101):  # latency i + 2 ms, of which the gateway timed i ms
        stats.answer("clear", (i + 2) / 1e3, 0.0, "rule", None, None, gateway_s=i / 1e3)
    stats.answer("hazard", 0.004, 0.0, "rule", None, None)  # an answer without timings
    summary = stats.summary()
    assert summary["clear"]["gateway_ms"]["count"] == 100
    assert summary["clear"]["gateway_ms"]["p99"] == pytest.approx(99.0, rel=2e-3)
    assert summary["clear"]["latency_ms"]["p99"] == pytest.approx(101.0, rel=2e-3)
    assert summary["hazard"]["gateway_ms"]["count"] == 0
    report = _report(None, [3])
    report["runs"][0]["kinds"] = summary
    md = render_markdown(report)
    assert ("The gateway's own time (its `timings_ms.total`, from its receipt to its answer, "
            "ms): 3 streams clear p50 50.02 p99 99.01 (latency p99 101.06), all p50 50.02 "
            "p99 99.01 (latency p99 101.06).") in md  # (HdrHistogram's bucket values)
    assert "gateway's own time" not in render_markdown(_report(None, [3]))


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


def test_the_gateways_rule_calls_say_why_decisions_were_taken_in_process() -> None:
    report = _report(None, [3, 6])
    counters = report["runs"][1]["services"]["gateway"]["counters"]
    counters["dual_aeb_gateway_rule_calls_total{outcome=ok}"] = 120.0
    counters["dual_aeb_gateway_rule_calls_total{outcome=timeout}"] = 3.0
    counters["dual_aeb_gateway_rule_calls_total{outcome=breaker_open}"] = 57.0
    report["runs"][0]["services"]["gateway"]["scraped"] = False
    md = render_markdown(report)
    assert "| 6 | outcome=ok 120, outcome=timeout 3, outcome=breaker_open 57 |" in md
    assert "| 3 | n/a |" in md


def test_the_plot_is_written(tmp_path) -> None:
    from bench.loadtest.plot import plot_latency_vs_load

    path = plot_latency_vs_load(_report(None, [1, 2, 4]), tmp_path / "p.png")
    assert path.read_bytes().startswith(b"\x89PNG")


def _replica_services() -> dict:
    def mllm(batches: int, total: float, queue_max: float, rss: float) -> dict:
        return {"url": "u", "scraped": True, "counters": {},
                "histograms": {"dual_aeb_mllm_batch_size{mode=decision}": {
                    "count": batches, "mean": total / batches, "buckets": {"1": batches}}},
                "gauges": {"dual_aeb_mllm_queue_depth": {"max": queue_max, "mean": 0.5,
                                                         "samples": 4}},
                "process": {"source": "proc", "cpu_cores": 0.25, "cpu_s": 1.0,
                            "rss_mb_max": rss}}

    info = "dual_aeb_gateway_mllm_replica_info{upstream=%s,url=%s}"
    flight = "dual_aeb_gateway_mllm_replica_inflight{upstream=%s}"
    calls = "dual_aeb_gateway_mllm_replica_calls_total{outcome=%s,upstream=%s}"
    gauge = {"max": 1.0, "mean": 1.0, "samples": 4}
    gateway = {"url": "http://gw", "scraped": True, "process": {
        "source": "proc", "cpu_cores": 0.5, "cpu_s": 2.0, "rss_mb_max": 80.0},
        "counters": {calls % ("ok", "mllm-0"): 7.0, calls % ("ok", "mllm-1"): 3.0,
                     calls % ("timeout", "mllm-1"): 1.0,
                     "dual_aeb_gateway_mllm_calls_total{outcome=ok}": 10.0},
        "histograms": {},
        # the gateway lists b first: its mllm-0 is the load test's second URL
        "gauges": {info % ("mllm-0", "http://b:1"): gauge, info % ("mllm-1", "http://a:1"): gauge,
                   flight % "mllm-0": {"max": 2.0, "mean": 0.5, "samples": 4},
                   flight % "mllm-1": {"max": 1.0, "mean": 0.25, "samples": 4}}}
    return {"gateway": gateway, "mllm-0": mllm(4, 6.0, 3.0, 100.0),
            "mllm-1": mllm(6, 6.0, 1.0, 120.0)}


REPLICAS = [{"name": "mllm-0", "service": "mllm-0", "url": "http://a:1",
             "gateway_url": "http://a:1"},
            {"name": "mllm-1", "service": "mllm-1", "url": "http://b:1",
             "gateway_url": "http://b:1"}]


def test_each_mllm_replica_has_its_own_numbers_and_the_totals_add_up() -> None:
    from bench.loadtest.report import mllm_replicas

    got = mllm_replicas(_replica_services(), REPLICAS)
    a, b = got["replicas"]
    assert (a["gateway_upstream"], b["gateway_upstream"]) == ("mllm-1", "mllm-0")  # by URL
    assert a["batches"] == {"count": 4, "mean": 1.5, "buckets": {"1": 4}}
    assert a["queue_depth"] == {"max": 3.0, "mean": 0.5}
    assert a["gateway_calls"] == {"ok": 3.0, "timeout": 1.0}
    assert b["gateway_calls"] == {"ok": 7.0} and b["gateway_inflight"]["max"] == 2.0
    total = got["total"]
    assert total["batches"] == {"count": 10, "mean": 1.2, "buckets": {"1": 10}}
    assert total["gateway_calls"] == {"ok": 10.0, "timeout": 1.0}
    assert total["process"] == {"cpu_cores": 0.5, "cpu_s": 2.0, "rss_mb_max": 220.0}
    no_info = _replica_services()
    no_info["gateway"]["gauges"] = {}  # a gateway not listing its replicas: no per-replica calls
    assert [r["gateway_calls"] for r in mllm_replicas(no_info, REPLICAS)["replicas"]] == [
        None, None]


def test_the_markdown_has_a_row_per_replica_and_one_for_all() -> None:
    from bench.loadtest.report import mllm_replicas

    report = _report(None, [3])
    run = report["runs"][0]
    run["services"] = _replica_services()
    run["mllm_replicas"] = mllm_replicas(run["services"], REPLICAS)
    report["target"]["mllm_replicas"] = REPLICAS
    md = render_markdown(report)
    assert "| 3 | mllm-0 (http://a:1) | 4 | 1.50 | <=1: 4 | 3 / 0.5 | 1 / 0.25 | ok 3, " \
           "timeout 1 | |" in md
    assert "| 3 | mllm-1 (http://b:1) | 6 | 1.00 | <=1: 6 | 1 / 0.5 | 2 / 0.5 | ok 7 | |" in md
    assert "| 3 | all (2) | 10 | 1.20 | <=1: 10 | per replica |" in md
    assert "| 3 | MLLM replicas together (2) | 0.5 | 2 | n/a | 220 (sum of maxima) | sum |" in md
    assert "| embedded, 2 replicas | 3 x 20 |" in md


def test_one_replica_keeps_the_table_of_one_mllm() -> None:
    from bench.loadtest.report import mllm_replicas

    report = _report(None, [3])
    run = report["runs"][0]
    services = _replica_services()
    run["services"] = {"gateway": services["gateway"], "mllm": services["mllm-0"]}
    one = [{"name": "mllm-0", "service": "mllm", "url": "http://a:1", "gateway_url": None}]
    run["mllm_replicas"] = mllm_replicas(run["services"], one)
    report["target"]["mllm_replicas"] = one
    md = render_markdown(report)
    assert "| streams | MLLM batches | mean batch size |" in md and "all (" not in md
    assert "| 3 | 4 | 1.50 | <=1: 4 | 3 / 0.5 |" in md
    assert "replicas" not in md


LINE = "cpu  5193701 823610 331145 4790043 27193 0 28430 46466 0 0"


def test_the_cpu_line_is_read_by_its_columns() -> None:
    s = parse_cpu_line(LINE + "\n", at=3.0)
    assert s == HostSample(3.0, 5193701 + 823610 + 331145 + 0 + 28430, 46466,
                           5193701 + 823610 + 331145 + 4790043 + 27193 + 0 + 28430 + 46466)
    for bad in ("cpu0 1 2 3 4 5 6 7 8", "cpu 1 2 3", "intr 1 2 3 4 5 6 7 8"):
        with pytest.raises(ValueError):
            parse_cpu_line(bad, at=0.0)


def test_this_machine_is_read_where_linux_has_proc_stat() -> None:
    if not hoststat.PROC_STAT.exists():
        pytest.skip("no /proc/stat")
    a = hoststat.read(1.0)
    assert a is not None and a.at == 1.0 and a.total >= a.busy + a.steal > 0


def _samples(steps: list[tuple[int, int, int]], hz: int = 100) -> list[HostSample]:
    """Samples a second apart: per step (busy, steal, idle) ticks on top of the last."""
    out, busy, steal, total = [HostSample(10.0, 0, 0, 0)], 0, 0, 0
    for k, (b, s, i) in enumerate(steps, start=1):
        busy, steal, total = busy + b, steal + s, total + b + s + i
        out.append(HostSample(10.0 + k, busy, steal, total))
    return out


def test_late_answers_are_placed_in_their_interval_beside_its_steal() -> None:
    # 2 CPUs at 100 ticks/s: 200 ticks a second; the third second has 30 % stolen
    samples = _samples([(100, 0, 100), (120, 0, 80), (80, 60, 60), (100, 0, 100)])
    late = [12.1, 12.5, 12.9, 13.4, 9.0]  # three in [12, 13), one in [13, 14), one before
    h = host_summary(samples, late, ticks_per_s=100)
    assert h is not None
    assert h["intervals"] == 4 and h["late"] == 5 and h["late_outside"] == 1
    assert [step["late"] for step in h["timeline"]] == [0, 0, 3, 1]
    assert [step["steal_share"] for step in h["timeline"]] == [0.0, 0.0, 0.3, 0.0]
    assert h["timeline"][1]["busy_cores"] == pytest.approx(1.2)
    assert h["busy_cores"] == pytest.approx(1.0)  # 400 busy ticks over 4 s at 100 ticks/s
    assert h["steal_share"] == pytest.approx(60 / 800)
    assert h["steal_share_max"] == pytest.approx(0.3)
    assert h["late_in_stolen_intervals"] == 3 and h["late_intervals"] == 2
    assert h["steal_share_late_intervals"] == pytest.approx(60 / 400)
    assert h["steal_share_other_intervals"] == 0.0


def test_no_late_answers_and_too_few_samples() -> None:
    h = host_summary(_samples([(50, 2, 148), (50, 0, 150)]), [], ticks_per_s=100)
    assert h is not None and h["late"] == 0 and h["late_intervals"] == 0
    assert h["steal_share_late_intervals"] is None
    assert h["steal_share_other_intervals"] == pytest.approx(2 / 400)
    assert host_summary(_samples([]), [1.0], ticks_per_s=100) is None


def test_late_answers_keep_their_intended_send_time() -> None:
    stats = RunStats(50.0, ("hazard", "clear"))
    stats.answer("clear", 0.070, 0.0, "rule", None, None, intended=5.0)  # late
    stats.answer("clear", 0.055, 0.0, "rule", None, None, intended=6.0)  # over budget only
    stats.answer("clear", 0.090, 0.0, "rule", None, None)  # late, no time given
    assert stats.late_at == [5.0] and stats.kinds["all"].late == 2


def test_the_report_has_the_machines_cpu_where_it_was_read() -> None:
    report = _report(None, [3, 6])
    assert "The machine's CPU" not in render_markdown(report)
    report["runs"][1]["host"] = host_summary(
        _samples([(100, 0, 100), (80, 60, 60)]), [11.5, 11.6], ticks_per_s=100)
    report["target"]["gateway_local"] = True
    md = render_markdown(report)
    assert "The machine's CPU (the gateway's" in md
    assert "| 6 | n/a | 0.9 | 15.0 | 30.0 | 2 | 2 | 1 of 2 | 30.0 | 0.0 |" in md  # (older report)
    report["runs"][1]["cpu_calibration_ms"] = 21.37
    assert "| 6 | 21.37 | 0.9 | 15.0 |" in render_markdown(report)
    report["target"]["gateway_local"] = False
    assert "the load test's, not the gateway's" in render_markdown(report)


def test_calibration_times_the_fixed_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """The median of the rounds, in ms, of the same loop each time."""
    ticks = iter([0.0, 0.010, 1.0, 1.030, 2.0, 2.020])  # 10, 30 and 20 ms
    monkeypatch.setattr(hoststat.time, "perf_counter", lambda: next(ticks))
    assert hoststat.calibrate(rounds=3) == 20.0
    monkeypatch.undo()
    assert 0 < hoststat.calibrate(rounds=1) < 10_000


def test_the_processes_table_gives_each_ones_cpu_a_request() -> None:
    report = _report(None, [3, 6])
    report["runs"][1]["requests"] = {"measured": 500, "warmup": 40}  # CPU 1.0 s: 2 ms each
    md = render_markdown(report)
    assert "| 6 | gateway | 0.5 | 1 | 2 | 80 | proc |" in md
    assert "| 3 | gateway | 0.5 | 1 | n/a | 80 | proc |" in md  # no count of requests


def test_the_watchers_warm_up_scrapes_once_and_keeps_nothing() -> None:
    """`warm_up` (before the load starts) uses every target's /metrics once; the counters
    still run from `start` to `stop`."""
    import asyncio
    import contextlib

    from bench.loadtest.scrape import Target, Watcher

    async def go() -> tuple[int, dict]:
        hits = 0

        async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            nonlocal hits
            with contextlib.suppress(asyncio.IncompleteReadError, ConnectionError):
                while await reader.readuntil(b"\r\n\r\n"):
                    hits += 1
                    text = f"# TYPE x_total counter\nx_total {10 * hits}\n".encode()
                    writer.write(b"HTTP/1.1 200 OK\r\ncontent-type: text/plain\r\n"
                                 b"content-length: %d\r\n\r\n%s" % (len(text), text))
                    await writer.drain()
            writer.close()

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        watcher = Watcher([Target("svc", f"http://127.0.0.1:{port}")], interval_s=60)
        await watcher.warm_up()
        warmed = hits
        await watcher.start()
        out = await watcher.stop()
        server.close()
        return warmed, out["svc"]

    warmed, svc = asyncio.run(go())
    assert warmed == 1
    assert svc["scraped"] and svc["counters"] == {"x_total": 10.0}  # 30 - 20: start to stop
