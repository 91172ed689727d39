"""The report of a load test, as JSON and as Markdown: pure (a dict in, text out).

The JSON holds everything measured (`runs[i].kinds` per stream kind, `runs[i].services`
every counter, histogram and gauge the services exposed, `runs[i].mllm_replicas` each MLLM
replica's batches, queue, process and the gateway's calls to it, and their totals); the
Markdown picks the tables a reader needs: latency per kind, answers by source and fallback
reason, the MLLM's batches and queue (per replica when there are several), the processes,
the knee of a sweep, and a row for the README. A latency profile is named as a profile at
the top of both, never as a device.
"""

from __future__ import annotations

import json

from .hoststat import CALIBRATION_LOOP
from .stats import LATE_SLACK_MS

__all__ = ["mllm_replicas", "render_json", "render_markdown"]

BATCH_HISTOGRAM = "dual_aeb_mllm_batch_size"
QUEUE_GAUGE = "dual_aeb_mllm_queue_depth"
INFLIGHT_GAUGE = "dual_aeb_gateway_mllm_inflight"
OVER_BUDGET_COUNTER = "dual_aeb_gateway_over_budget_total"
MLLM_CALLS_COUNTER = "dual_aeb_gateway_mllm_calls_total"
RULE_CALLS_COUNTER = "dual_aeb_gateway_rule_calls_total"
REPLICA_INFO_GAUGE = "dual_aeb_gateway_mllm_replica_info"
REPLICA_CALLS_COUNTER = "dual_aeb_gateway_mllm_replica_calls_total"
REPLICA_INFLIGHT_GAUGE = "dual_aeb_gateway_mllm_replica_inflight"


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


def _workers(report: dict) -> str:
    """How the load test ran the stack it started (nothing for services it did not)."""
    target = report["target"]
    workers = target.get("prepare_workers")
    if workers is None:
        return ""
    text = f", gateway with {workers} prepare workers" if workers \
        else ", gateway calling the rule service"
    if target.get("mllm_nice") is not None and target.get("mllm_service") != "none":
        text += f", MLLM at niceness {target['mllm_nice']}"
        if target.get("mllm_cpu_idle") and target.get("mllm_service") == "embedded":
            text += " and SCHED_IDLE"
    return text


def _mllm_service(report: dict) -> str:
    target = report["target"]
    name = target.get("mllm_service") or "external"
    if len(target.get("mllm_replicas") or []) > 1:
        name += f", {len(target['mllm_replicas'])} replicas"
    if report.get("profile"):
        name += f" + profile {report['profile']['name']}"
    elif report.get("detected_profiles"):
        name += " + profile " + ", ".join(p["profile"] for p in report["detected_profiles"])
    return name


def _labels(key: str) -> tuple[str, dict[str, str]]:
    """`name{a=1,b=2}` (the services' sample keys) -> (name, labels)."""
    name, _, rest = key.partition("{")
    return name, dict(part.split("=", 1) for part in rest.rstrip("}").split(",") if "=" in part)


def _merge_batches(found: list[dict]) -> dict | None:
    """Batch histograms (count, mean, buckets) added together, or None when there are none."""
    count = sum(v["count"] for v in found)
    if not count:
        return None
    sizes: dict[str, int] = {}
    for v in found:
        for le, n in v["buckets"].items():
            sizes[le] = sizes.get(le, 0) + n
    return {"count": count, "mean": sum(v["mean"] * v["count"] for v in found) / count,
            "buckets": sizes}


def _batches_of(service: dict) -> dict | None:
    """The MLLM service's batches over the run, all modes together."""
    return _merge_batches([v for k, v in service.get("histograms", {}).items()
                           if k.split("{")[0] == BATCH_HISTOGRAM])


def _batch_cells(batches: dict | None) -> tuple[str, str, str]:
    if batches is None:
        return "n/a", "n/a", "n/a"
    return (str(batches["count"]), f"{batches['mean']:.2f}",
            ", ".join(f"<={le}: {n}" for le, n in batches["buckets"].items()))


def _batch(services: dict) -> tuple[str, str, str]:
    """(batches, mean size, distribution) of the MLLM over the run, all modes together."""
    return _batch_cells(_batches_of(services.get("mllm", {})))


def _gauge_of(service: dict, name: str, **labels: str) -> dict | None:
    """Max and mean over the run of the gauge `name` (its samples with `labels`; the max
    of each over several)."""
    found = [v for k, v in service.get("gauges", {}).items()
             if (parsed := _labels(k))[0] == name
             and all(parsed[1].get(lk) == lv for lk, lv in labels.items())]
    if not found:
        return None
    return {"max": max(v["max"] for v in found), "mean": max(v["mean"] for v in found)}


def _gauge_cell(stats: dict | None) -> str:
    return "n/a" if stats is None else f"{stats['max']:g} / {stats['mean']:g}"


def _gauge(services: dict, service: str, name: str) -> str:
    return _gauge_cell(_gauge_of(services.get(service, {}), name))


def _gateway_upstreams(gateway: dict, replicas: list[dict]) -> list[str | None]:
    """The gateway's `upstream` label for each replica: the name its
    `dual_aeb_gateway_mllm_replica_info` gives the URL it calls for that replica; else,
    when it lists as many replicas, the replica's own name (`mllm-i`, the same order);
    else None."""
    info = {}
    for key in gateway.get("gauges", {}):
        name, labels = _labels(key)
        if name == REPLICA_INFO_GAUGE and labels.get("upstream"):
            info[labels.get("url", "").rstrip("/")] = labels["upstream"]
    listed = set(info.values())
    out = []
    for r in replicas:
        url = (r.get("gateway_url") or r.get("url") or "").rstrip("/")
        if url and url in info:
            out.append(info[url])
        elif len(listed) == len(replicas) and r["name"] in listed:
            out.append(r["name"])
        else:
            out.append(None)
    return out


def _replica_calls(gateway: dict, upstream: str | None) -> dict[str, float] | None:
    """The gateway's calls to one replica over the run, by outcome."""
    if upstream is None or not gateway.get("scraped"):
        return None
    out = {}
    for key, value in gateway.get("counters", {}).items():
        name, labels = _labels(key)
        if name == REPLICA_CALLS_COUNTER and labels.get("upstream") == upstream:
            out[labels.get("outcome", "total")] = value
    return dict(sorted(out.items()))


def _sum_or_none(values: list[float | None]) -> float | None:
    return None if not values or any(v is None for v in values) else round(sum(values), 3)


def mllm_replicas(services: dict, replicas: list[dict]) -> dict:
    """Per MLLM replica (`replicas`: the target's, in the gateway's order) its batches,
    queue depth, process and the gateway's calls to it and calls in flight there; and the
    totals that add up: batches, the gateway's calls by outcome, CPU (cores, seconds) and
    the sum of the replicas' RSS maxima (each replica's process complete, else None)."""
    gateway = services.get("gateway", {})
    rows = []
    for r, upstream in zip(replicas, _gateway_upstreams(gateway, replicas), strict=True):
        svc = services.get(r["service"], {})
        rows.append({
            "name": r["name"], "service": r["service"], "url": r.get("url"),
            "scraped": bool(svc.get("scraped")), "batches": _batches_of(svc),
            "queue_depth": _gauge_of(svc, QUEUE_GAUGE), "gateway_upstream": upstream,
            "gateway_calls": _replica_calls(gateway, upstream),
            "gateway_inflight": None if upstream is None else _gauge_of(
                gateway, REPLICA_INFLIGHT_GAUGE, upstream=upstream),
            "process": svc.get("process")})
    calls: dict[str, float] = {}
    for row in rows:
        for outcome, n in (row["gateway_calls"] or {}).items():
            calls[outcome] = calls.get(outcome, 0.0) + n
    procs = [row["process"] or {} for row in rows]
    total = {
        "replicas": len(rows),
        "batches": _merge_batches([row["batches"] for row in rows if row["batches"]]),
        "gateway_calls": dict(sorted(calls.items())) if any(
            row["gateway_calls"] is not None for row in rows) else None,
        "process": {key: _sum_or_none([p.get(key) for p in procs])
                    for key in ("cpu_cores", "cpu_s", "rss_mb_max")}}
    return {"replicas": rows, "total": total}


def _counter(services: dict, service: str, name: str) -> str:
    if not services.get(service, {}).get("scraped"):
        return "n/a"
    counters = services[service].get("counters", {})
    found = {k[len(name):].strip("{}") or "total": v for k, v in counters.items()
             if k.split("{")[0] == name}
    return _calls_cell(found)


def _several(run: dict) -> bool:
    return len((run.get("mllm_replicas") or {}).get("replicas", [])) > 1


def _calls_cell(calls: dict | None) -> str:
    if calls is None:
        return "n/a"
    return ", ".join(f"{k} {v:g}" for k, v in calls.items()) or "0"


def _replica_table(runs: list[dict]) -> list[str]:
    """The batch table with one row per MLLM replica and one for all of them together."""
    lines = ["| streams | MLLM replica | MLLM batches | mean batch size | batch sizes | MLLM "
             "queue depth max / mean | gateway MLLM calls in flight max / mean | gateway MLLM "
             "calls | gateway over_budget |", "|---|---|---|---|---|---|---|---|---|"]
    for run in runs:
        svc, replicas = run["services"], run["mllm_replicas"]
        for row in replicas["replicas"]:
            batches, mean, dist = _batch_cells(row["batches"])
            label = row["name"] + (f" ({row['url']})" if row["url"] else " (not seen)")
            lines.append(f"| {run['streams']} | {label} | {batches} | {mean} | {dist} | "
                         f"{_gauge_cell(row['queue_depth'])} | "
                         f"{_gauge_cell(row['gateway_inflight'])} | "
                         f"{_calls_cell(row['gateway_calls'])} | |")
        batches, mean, dist = _batch_cells(replicas["total"]["batches"])
        lines.append(f"| {run['streams']} | all ({replicas['total']['replicas']}) | {batches} | "
                     f"{mean} | {dist} | per replica | "
                     f"{_gauge(svc, 'gateway', INFLIGHT_GAUGE)} | "
                     f"{_counter(svc, 'gateway', MLLM_CALLS_COUNTER)} | "
                     f"{_counter(svc, 'gateway', OVER_BUDGET_COUNTER)} |")
    return lines


def _warmup(run: dict) -> str:
    w = run["warmup"]
    return (f"{run['streams']} streams {w['latency_ms']['count']} answers, max "
            f"{_ms(w['latency_ms']['max'])} ms, late {w['late']}, errors "
            f"{sum(w['errors'].values())}")


def _per_request(process: dict, requests: int | None) -> float | None:
    """[ms] a process's CPU over the measured requests."""
    if not requests or process.get("cpu_s") is None:
        return None
    return round(process["cpu_s"] * 1e3 / requests, 3)


def _pct(share: float | None) -> str:
    return "-" if share is None else f"{share * 100:.1f}"


def _host_table(report: dict) -> list[str]:
    """The machine's CPU (`hoststat`) per count, and where the late answers fell."""
    runs = [run for run in report["runs"] if run.get("host")]
    if not runs:
        return []
    loop = f"{CALIBRATION_LOOP:_}"
    where = "the gateway's" if report["target"].get("gateway_local", True) else \
        "the load test's, not the gateway's"
    lines = ["", f"## The machine's CPU ({where}: /proc/stat, between scrapes)", "",
             "Steal: the share of vCPU time the hypervisor took while this machine had work "
             "(none on bare metal). Late answers are placed by their intended send time. "
             f"Calibration: the load test's time for `sum(range({loop}))` just before the "
             "count's load (the machine's speed then: lower is faster; compare runs by it).",
             "", "| streams | calibration [ms] | busy cores | steal % | steal % max (interval) "
             "| late | late in intervals with steal | intervals with late answers | steal % "
             "there | steal % elsewhere |", "|---|---|---|---|---|---|---|---|---|---|"]
    for run in runs:
        h = run["host"]
        lines.append(f"| {run['streams']} | {_num(run.get('cpu_calibration_ms'))} | "
                     f"{_num(h['busy_cores'])} | {_pct(h['steal_share'])} | "
                     f"{_pct(h['steal_share_max'])} | {h['late']} | "
                     f"{h['late_in_stolen_intervals']} | {h['late_intervals']} of "
                     f"{h['intervals']} | {_pct(h['steal_share_late_intervals'])} | "
                     f"{_pct(h['steal_share_other_intervals'])} |")
    return lines


def _gateway_time_lines(runs: list[dict]) -> list[str]:
    """The gateway's own time per kind (its `timings_ms.total`, receipt to answer) beside
    the latency: the difference is outside its clock (the client's send lag, the way there
    and back, the gateway's event loop taking the request up and writing the answer)."""
    parts = []
    for run in runs:
        kinds = [(kind, s["gateway_ms"], s["latency_ms"]) for kind, s in run["kinds"].items()
                 if s.get("gateway_ms", {}).get("count")]
        if kinds:
            parts.append(f"{run['streams']} streams " + ", ".join(
                f"{kind} p50 {_ms(own['p50'])} p99 {_ms(own['p99'])} (latency p99 "
                f"{_ms(lat['p99'])})" for kind, own, lat in kinds))
    if not parts:
        return []
    return ["", "The gateway's own time (its `timings_ms.total`, from its receipt to its "
            "answer, ms): " + "; ".join(parts) + ". The rest of a latency is outside the "
            "gateway's clock: the client's send lag, the way there and back, and the "
            "gateway's event loop taking the request up and writing the answer."]


def _stream_lines(runs: list[dict], worst: int = 3) -> list[str]:
    """Each count's spread of the streams' own p99, and its highest streams with their kind
    and phase: with fixed arrivals the streams whose phases cluster set the tail."""
    lines = []
    for run in runs:
        tails = [s for s in run.get("by_stream", []) if s["p99"] is not None]
        if not tails:
            continue
        p99s = sorted(s["p99"] for s in tails)
        top = sorted(tails, key=lambda s: -s["p99"])[:worst]
        named = ", ".join(
            f"stream {s['stream']} ({s['kind']}"
            + ("" if s["phase_ms"] is None else f", phase {s['phase_ms']:.1f} ms")
            + f") {_ms(s['p99'])}" for s in top)
        lines.append(f"- {run['streams']} streams: p99 by stream {_ms(p99s[0])}-{_ms(p99s[-1])}"
                     f" (median {_ms(p99s[len(p99s) // 2])}); the highest: {named}.")
    if not lines:
        return []
    return ["", "Each stream's own p99 (ms; with fixed arrivals a stream sends at its phase in "
            "the period, every period):", "", *lines]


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
        f" ({report['target']['stack']}){_workers(report)}.",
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
    lines += _stream_lines(report["runs"])
    lines += ["", "## Answers by source and fallback reason", "",
              "| streams | kind | source | fallback_reason | MLLM model |", "|---|---|---|---|---|"]
    for run in report["runs"]:
        for kind, s in run["kinds"].items():
            lines.append(f"| {run['streams']} | {kind} | {_counts(s['sources'])} | "
                         f"{_counts(s['fallback_reasons'])} | {_counts(s['mllm_models'])} |")
    lines += ["", "## MLLM batches and queue, gateway MLLM calls", ""]
    if any(_several(run) for run in report["runs"]):
        lines += _replica_table(report["runs"])
    else:
        lines += ["| streams | MLLM batches | mean batch size | batch sizes | MLLM queue depth "
                  "max / mean | gateway MLLM calls in flight max / mean | gateway MLLM calls | "
                  "gateway over_budget |", "|---|---|---|---|---|---|---|---|"]
        for run in report["runs"]:
            svc = run["services"]
            batches, mean, dist = _batch(svc)
            lines.append(f"| {run['streams']} | {batches} | {mean} | {dist} | "
                         f"{_gauge(svc, 'mllm', QUEUE_GAUGE)} | "
                         f"{_gauge(svc, 'gateway', INFLIGHT_GAUGE)} | "
                         f"{_counter(svc, 'gateway', MLLM_CALLS_COUNTER)} | "
                         f"{_counter(svc, 'gateway', OVER_BUDGET_COUNTER)} |")
    lines += ["", "## Gateway rule-service calls", "",
              "Where the rule decisions came from: through the rule service, the calls that "
              "timed out or failed, that the open breaker held back and that the budget left "
              "no time for (each answered by the in-process rule, `rule_service_unavailable`); "
              "with prepare workers, `ok` from a worker, `busy` (every worker full: the "
              "gateway's loop prepared it, no fallback reason), `queued` (past the loop's "
              "share of preparing, a worker answered it by the deadline), `shed` (none did: "
              "answered 503, an error `http_503` above), and `timeout`, `error` and "
              "`no_time` (the loop's fallback, `rule_service_unavailable`).", "",
              "| streams | rule-service calls by outcome |", "|---|---|"]
    for run in report["runs"]:
        lines.append(f"| {run['streams']} | "
                     f"{_counter(run['services'], 'gateway', RULE_CALLS_COUNTER)} |")
    lines += ["", "## Processes (over the run)", "",
              "CPU ms a request: the process's CPU over the measured requests (what sizing a "
              "box for more streams scales).", "",
              "| streams | process | CPU cores | CPU s | CPU ms a request | RSS max MB | read "
              "from |",
              "|---|---|---|---|---|---|---|"]
    for run in report["runs"]:
        measured = run.get("requests", {}).get("measured")
        for name, svc in run["services"].items():
            p = svc["process"]
            lines.append(f"| {run['streams']} | {name} | {_num(p['cpu_cores'])} | "
                         f"{_num(p['cpu_s'])} | {_num(_per_request(p, measured))} | "
                         f"{_num(p['rss_mb_max'])} | {p['source'] or 'not available'} |")
        if _several(run):
            total = run["mllm_replicas"]["total"]
            p = total["process"]
            lines.append(f"| {run['streams']} | MLLM replicas together ({total['replicas']}) | "
                         f"{_num(p['cpu_cores'])} | {_num(p['cpu_s'])} | "
                         f"{_num(_per_request(p, measured))} | "
                         f"{_num(p['rss_mb_max'])} (sum of maxima) | sum |")
    lines += _host_table(report)
    lags = [(run["streams"], run["kinds"]["all"]["send_lag_ms"]) for run in report["runs"]]
    lines += ["", "Client send lag (intended to actual send, ms): " + "; ".join(
        f"{n} streams p99 {_ms(lag['p99'])}, max {_ms(lag['max'])}" for n, lag in lags) + "."]
    lines += _gateway_time_lines(report["runs"])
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
