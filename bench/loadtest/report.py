"""The report of a load test, as JSON and as Markdown: pure (a dict in, text out).

The JSON holds everything measured (`runs[i].kinds` per stream kind, `runs[i].services`
every counter, histogram and gauge the services exposed); the Markdown picks the tables a
reader needs: latency per kind, answers by source and fallback reason, the MLLM's batches
and queue, the processes, the knee of a sweep, and a row for the README. A latency profile
is named as a profile at the top of both, never as a device.
"""

from __future__ import annotations

import json

from .stats import LATE_SLACK_MS

__all__ = ["render_json", "render_markdown"]

BATCH_HISTOGRAM = "dual_aeb_mllm_batch_size"
QUEUE_GAUGE = "dual_aeb_mllm_queue_depth"
INFLIGHT_GAUGE = "dual_aeb_gateway_mllm_inflight"
OVER_BUDGET_COUNTER = "dual_aeb_gateway_over_budget_total"
MLLM_CALLS_COUNTER = "dual_aeb_gateway_mllm_calls_total"


def render_json(report: dict) -> str:
    return json.dumps(report, indent=2, sort_keys=False) + "\n"


def _ms(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def _num(value: float | None) -> str:
    return "n/a" if value is None else f"{value:g}"


def _counts(counts: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) or "none"


def _label(profile: dict | None) -> str:
    return profile["label"] if profile else ""


def _mllm_service(report: dict) -> str:
    target = report["target"]
    name = target.get("mllm_service") or "external"
    if report.get("profile"):
        name += f" + profile {report['profile']['name']}"
    elif report.get("detected_profiles"):
        name += " + profile " + ", ".join(p["profile"] for p in report["detected_profiles"])
    return name


def _batch(services: dict) -> tuple[str, str, str]:
    """(batches, mean size, distribution) of the MLLM over the run, all modes together."""
    hists = services.get("mllm", {}).get("histograms", {})
    found = {k: v for k, v in hists.items() if k.split("{")[0] == BATCH_HISTOGRAM}
    if not found:
        return "n/a", "n/a", "n/a"
    count = sum(v["count"] for v in found.values())
    mean = sum(v["mean"] * v["count"] for v in found.values()) / count
    dist: dict[str, int] = {}
    for v in found.values():
        for le, n in v["buckets"].items():
            dist[le] = dist.get(le, 0) + n
    return str(count), f"{mean:.2f}", ", ".join(f"<={le}: {n}" for le, n in dist.items())


def _gauge(services: dict, service: str, name: str) -> str:
    gauges = services.get(service, {}).get("gauges", {})
    found = [v for k, v in gauges.items() if k.split("{")[0] == name]
    if not found:
        return "n/a"
    return f"{max(v['max'] for v in found):g} / {max(v['mean'] for v in found):g}"


def _counter(services: dict, service: str, name: str) -> str:
    if not services.get(service, {}).get("scraped"):
        return "n/a"
    counters = services[service].get("counters", {})
    found = {k[len(name):].strip("{}") or "total": v for k, v in counters.items()
             if k.split("{")[0] == name}
    return ", ".join(f"{k} {v:g}" for k, v in found.items()) or "0"


def _warmup(run: dict) -> str:
    w = run["warmup"]
    return (f"{run['streams']} streams {w['latency_ms']['count']} answers, max "
            f"{_ms(w['latency_ms']['max'])} ms, late {w['late']}, errors "
            f"{sum(w['errors'].values())}")


def render_markdown(report: dict) -> str:
    cfg, machine = report["config"], report["machine"]
    budget = cfg["budget_ms"]
    lines = [f"# Gateway load test, {report['created']}", ""]
    if report.get("profile"):
        lines += [f"> **MLLM answers held to the {_label(report['profile'])}.**", ""]
    for p in report.get("detected_profiles", []):
        lines += [f"> **The MLLM URL answers through a latency profile ({p['profile']}, "
                  f"{p['device']}: S {p['decision_s']} s, F {p['full_s']} s): a profile, not "
                  "a measurement of that device.**", ""]
    lines += [
        f"Machine: {machine['description']}.",
        f"Target: gateway {report['target']['gateway']}, MLLM: {_mllm_service(report)}"
        f" ({report['target']['stack']}).",
        f"Load: {cfg['hz']:g} Hz per stream, {cfg['arrivals']} arrivals, {cfg['duration_s']:g} s "
        f"per stream count, budget {budget:g} ms, hazard share {cfg['hazard_share']:g} "
        f"(closing on a stopped car), {cfg['frame_size']} px PNG frames rendered at "
        f"{cfg['frame_hz']:g} Hz, 11-12 agents per scene, seed {cfg['seed']}.",
        "Latency in ms from each request's intended send time (open loop, HdrHistogram); "
        f"late: answers after budget + {LATE_SLACK_MS:g} ms; errors: requests without a "
        "decision.", "",
        "## Latency", "",
        "| streams | offered req/s | kind | answers | p50 | p90 | p99 | p99.9 | max | over "
        "budget | late | errors |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for run in report["runs"]:
        for kind, s in run["kinds"].items():
            lat = s["latency_ms"]
            lines.append(
                f"| {run['streams']} | {run['offered_rps']:g} | {kind} | {lat['count']} | "
                f"{_ms(lat['p50'])} | {_ms(lat['p90'])} | {_ms(lat['p99'])} | "
                f"{_ms(lat['p99_9'])} | {_ms(lat['max'])} | {s['over_budget']} | {s['late']} | "
                f"{_counts(s['errors']) if s['errors'] else 0} |")
    lines += ["", "## Answers by source and fallback reason", "",
              "| streams | kind | source | fallback_reason | MLLM model |", "|---|---|---|---|---|"]
    for run in report["runs"]:
        for kind, s in run["kinds"].items():
            lines.append(f"| {run['streams']} | {kind} | {_counts(s['sources'])} | "
                         f"{_counts(s['fallback_reasons'])} | {_counts(s['mllm_models'])} |")
    lines += ["", "## MLLM batches and queue, gateway MLLM calls", "",
              "| streams | MLLM batches | mean batch size | batch sizes | MLLM queue depth max / "
              "mean | gateway MLLM calls in flight max / mean | gateway MLLM calls | gateway "
              "over_budget |", "|---|---|---|---|---|---|---|---|"]
    for run in report["runs"]:
        svc = run["services"]
        batches, mean, dist = _batch(svc)
        lines.append(f"| {run['streams']} | {batches} | {mean} | {dist} | "
                     f"{_gauge(svc, 'mllm', QUEUE_GAUGE)} | "
                     f"{_gauge(svc, 'gateway', INFLIGHT_GAUGE)} | "
                     f"{_counter(svc, 'gateway', MLLM_CALLS_COUNTER)} | "
                     f"{_counter(svc, 'gateway', OVER_BUDGET_COUNTER)} |")
    lines += ["", "## Processes (over the run)", "",
              "| streams | process | CPU cores | CPU s | RSS max MB | read from |",
              "|---|---|---|---|---|---|"]
    for run in report["runs"]:
        for name, svc in run["services"].items():
            p = svc["process"]
            lines.append(f"| {run['streams']} | {name} | {_num(p['cpu_cores'])} | "
                         f"{_num(p['cpu_s'])} | {_num(p['rss_mb_max'])} | "
                         f"{p['source'] or 'not available'} |")
    lags = [(run["streams"], run["kinds"]["all"]["send_lag_ms"]) for run in report["runs"]]
    lines += ["", "Client send lag (intended to actual send, ms): " + "; ".join(
        f"{n} streams p99 {_ms(lag['p99'])}, max {_ms(lag['max'])}" for n, lag in lags) + "."]
    if cfg.get("warmup_s"):
        lines += ["", f"Warm-up ({cfg['warmup_s']:g} s before each count, not in the tables): "
                  + "; ".join(_warmup(run) for run in report["runs"]) + "."]
    lines.append("")
    knee = report.get("knee")
    if knee is not None:
        held = ", ".join(str(n) for n in knee["held"]) or "none"
        lines += ["## Knee", "",
                  f"Most streams held: **{knee['streams'] or 'none'}** ({knee['criterion']}; "
                  f"counts that held: {held}).", ""]
    lines += ["## README row", "",
              "| MLLM | streams x Hz | p50 | p90 | p99 | p99.9 | max | over budget | late |",
              "|---|---|---|---|---|---|---|---|---|"]
    for run in report["runs"]:
        s = run["kinds"]["all"]
        lat = s["latency_ms"]
        lines.append(f"| {_mllm_service(report)} | {run['streams']} x {cfg['hz']:g} | "
                     f"{_ms(lat['p50'])} | {_ms(lat['p90'])} | {_ms(lat['p99'])} | "
                     f"{_ms(lat['p99_9'])} | {_ms(lat['max'])} | {s['over_budget']} | "
                     f"{s['late']} |")
    return "\n".join(lines) + "\n"
