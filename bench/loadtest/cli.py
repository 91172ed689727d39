"""Open-loop load test of the gateway: many vehicle streams, each on its own schedule,
latency from each request's intended send time (HdrHistogram), answers by source and
fallback reason, the services' MLLM batches, queue depth, CPU and memory; with --sweep, the
knee. Writes DIR/report.json, DIR/report.md and DIR/latency_vs_load.png. Commands and
method: docs/loadtest.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import os
import platform
import sys
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

from cli.up import MLLM_NICE, PREPARE_WORKERS, niceness_value, workers_value

from .profile import PROFILES
from .schedule import ARRIVALS, KINDS
from .stack import MAX_REPLICAS, MLLM_KINDS, profile_service_names

__all__ = ["add_arguments", "run"]

PROG = "dual-aeb loadtest"
DEFAULT_GATEWAY = "http://127.0.0.1:8100"
RULE_PORT, MLLM_PORT = 8101, 8102  # `dual-aeb up`'s
DEFAULT_STREAMS = 20
# flags that shape the stack `--start-stack` starts, and their defaults there; without it
# each is refused, so that none is silently ignored
STACK_DEFAULTS = {"stack_mllm": "embedded", "mllm_nice": MLLM_NICE, "mllm_cpu_idle": True,
                  "prepare_workers": PREPARE_WORKERS, "mllm_replicas": 1,
                  "fake_mllm_delay_s": 0.2, "ready_timeout_s": 300.0}
# what to do instead, for services started by hand
_BY_HAND = {
    "mllm_nice": "start the MLLM with the niceness you want (`dual-aeb up --mllm-nice`)",
    "mllm_cpu_idle": "start the MLLM as you want it (`dual-aeb up --no-mllm-cpu-idle`)",
    "prepare_workers": "give the gateway `--prepare-workers` yourself",
    "mllm_replicas": "give --mllm-url once per replica",
}


class UsageError(Exception):
    """Bad input: reported as one line naming the flag, exit status 2."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    target = parser.add_argument_group("target")
    target.add_argument("--url", help=f"the gateway (default {DEFAULT_GATEWAY})")
    target.add_argument("--rule-url", help=f"the rule service, for its metrics and process "
                        f"(default: port {RULE_PORT} on the gateway's host)")
    target.add_argument("--mllm-url", action="append",
                        help=f"an MLLM replica, for its batches, queue and process (default: "
                        f"port {MLLM_PORT} on the gateway's host); repeat it for each replica, "
                        "in the gateway's order, so the i-th is the gateway's mllm-i")
    target.add_argument("--start-stack", action="store_true",
                        help="start rule, MLLM (and profile proxy) and gateway on free ports "
                        "for the test, stop them after")
    target.add_argument("--stack-mllm", choices=MLLM_KINDS,
                        help="with --start-stack: the MLLM service (embedded, the default: "
                        "`dual-aeb serve mllm`, its default model on this machine; fake: "
                        "gateway.fakes answering after --fake-mllm-delay-s; none: the rule "
                        "path only)")
    target.add_argument("--mllm-nice", type=niceness_value,
                        help=f"with --start-stack: the MLLM services' niceness (default "
                        f"{MLLM_NICE}), in the stack's one session, as `dual-aeb up --mllm-nice`")
    target.add_argument("--mllm-cpu-idle", action=argparse.BooleanOptionalAction,
                        help="with --start-stack: the embedded MLLM's threads at SCHED_IDLE (on "
                        "by default), as `dual-aeb up --mllm-cpu-idle`")
    target.add_argument("--prepare-workers", type=workers_value,
                        help=f"with --start-stack: the gateway's prepare workers (default "
                        f"{PREPARE_WORKERS}), as `dual-aeb up --prepare-workers` (0: the "
                        "gateway calls the rule service)")
    target.add_argument("--mllm-replicas", type=int,
                        help="with --start-stack: MLLM replicas (default 1; each with its own "
                        "profile proxy under --mllm-profile), the gateway calling each")
    target.add_argument("--fake-mllm-delay-s", type=float,
                        help=f"[s] with --stack-mllm fake: its answer time (default "
                        f"{STACK_DEFAULTS['fake_mllm_delay_s']:g})")
    target.add_argument("--mllm-profile", choices=sorted(PROFILES),
                        help="with --start-stack: hold every MLLM answer to the paper's "
                        "latency for that device (a profile, reported as one)")
    target.add_argument("--ready-timeout-s", type=float,
                        help=f"[s] with --start-stack: how long started services may take to "
                        f"be ready (default {STACK_DEFAULTS['ready_timeout_s']:g})")
    load = parser.add_argument_group("load")
    load.add_argument("--streams", type=int,
                      help=f"vehicle streams (default {DEFAULT_STREAMS}; or --sweep)")
    load.add_argument("--hz", type=float, default=20.0, help="[1/s] requests per stream")
    load.add_argument("--duration", type=float, default=30.0,
                      help="[s] per stream count")
    load.add_argument("--arrivals", choices=ARRIVALS, default="fixed",
                      help="fixed: every 1/hz at a per-stream phase; poisson: exponential gaps")
    load.add_argument("--budget-ms", type=float, default=50.0, help="[ms] sent with every "
                      "request")
    load.add_argument("--hazard-share", type=float, default=0.33,
                      help="share of streams closing on a stopped car")
    load.add_argument("--sweep", help="stream counts, e.g. 5,10,20,40 (instead of --streams)")
    load.add_argument("--seed", type=int, default=0, help="schedules, phases and layouts")
    load.add_argument("--frame-size", type=int, default=96, help="[px] square PNG frames")
    load.add_argument("--frame-hz", type=float, default=5.0,
                      help="[1/s] distinct frames per stream second (rendered before the run)")
    load.add_argument("--layouts", type=int, default=3,
                      help="scene layouts per stream kind (streams of a kind share them at "
                      "their own phases)")
    load.add_argument("--warmup-s", type=float, default=2.0,
                      help="[s] sent before the measured --duration, reported apart (cold "
                      "connections and caches, the services' first calls)")
    load.add_argument("--timeout-s", type=float, default=10.0,
                      help="[s] a request unanswered this long after its intended send time "
                      "counts as no_answer")
    load.add_argument("--settle-s", type=float, default=5.0,
                      help="[s] pause between the counts of a sweep")
    load.add_argument("--scrape-s", type=float, default=1.0,
                      help="[s] how often /metrics and the processes are sampled")
    out = parser.add_argument_group("output")
    out.add_argument("--out", type=Path, required=True, help="report directory")
    out.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _counts(args: argparse.Namespace) -> list[int]:
    if args.sweep is None:
        streams = DEFAULT_STREAMS if args.streams is None else args.streams
        if streams < 1:
            raise UsageError("--streams: must be at least 1")
        return [streams]
    if args.streams is not None:
        raise UsageError("--streams: not with --sweep, which names the stream counts")
    try:
        counts = sorted({int(part) for part in args.sweep.split(",") if part.strip()})
    except ValueError:
        raise UsageError(f"--sweep: expected stream counts like 5,10,20,40, got "
                         f"{args.sweep!r}") from None
    if not counts or counts[0] < 1:
        raise UsageError(f"--sweep: counts must be positive integers, got {args.sweep!r}")
    return counts


def _check(args: argparse.Namespace) -> list[int]:
    from .scenes import SCENE_STEP_S

    checks = [
        ("--hz", 0 < args.hz <= 1000, "must be in (0, 1000]"),
        ("--duration", 0 < args.duration <= 24 * 3600, "must be in (0, 86400] seconds"),
        ("--budget-ms", 0 < args.budget_ms <= 60_000, "must be in (0, 60000] ms"),
        ("--hazard-share", 0 <= args.hazard_share <= 1, "must be in [0, 1]"),
        ("--frame-size", 16 <= args.frame_size <= 2048, "must be in [16, 2048] px"),
        ("--frame-hz", 0 < args.frame_hz <= 1 / SCENE_STEP_S,
         f"must be in (0, {1 / SCENE_STEP_S:g}]"),
        ("--layouts", args.layouts >= 1, "must be at least 1"),
        ("--timeout-s", 0 < args.timeout_s <= 3600, "must be in (0, 3600] seconds"),
        ("--warmup-s", 0 <= args.warmup_s <= 3600, "must be in [0, 3600] seconds"),
        ("--settle-s", 0 <= args.settle_s <= 3600, "must be in [0, 3600] seconds"),
        ("--scrape-s", 0 < args.scrape_s <= 3600, "must be in (0, 3600] seconds"),
    ]
    for flag, ok, why in checks:
        if not ok:
            raise UsageError(f"{flag}: {why}")
    counts = _counts(args)
    stack_flags = [name for name in STACK_DEFAULTS if getattr(args, name) is not None]
    if not args.start_stack:
        if args.mllm_profile:
            raise UsageError("--mllm-profile: needs --start-stack; for services you started, "
                             "run `python -m bench.loadtest.profile` in front of each MLLM "
                             "replica yourself (docs/loadtest.md)")
        if stack_flags:
            name = stack_flags[0]
            flag = _flag(name) if name != "mllm_cpu_idle" or args.mllm_cpu_idle \
                else "--no-mllm-cpu-idle"
            instead = _BY_HAND.get(name, "it shapes only the stack the test starts")
            raise UsageError(f"{flag}: needs --start-stack; for services you started, "
                             f"{instead}")
    for name, default in STACK_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    stack_checks = [
        ("--fake-mllm-delay-s", 0 <= args.fake_mllm_delay_s <= 3600,
         "must be in [0, 3600] seconds"),
        ("--ready-timeout-s", 0 < args.ready_timeout_s <= 24 * 3600,
         "must be in (0, 86400] seconds"),
        ("--mllm-replicas", 1 <= args.mllm_replicas <= MAX_REPLICAS,
         f"must be in [1, {MAX_REPLICAS}]"),
    ]
    for flag, ok, why in stack_checks:
        if not ok:
            raise UsageError(f"{flag}: {why}")
    if args.start_stack:
        for flag in ("url", "rule_url", "mllm_url"):
            if getattr(args, flag) is not None:
                raise UsageError(f"{_flag(flag)}: not with --start-stack, which starts its own "
                                 "services")
        if args.mllm_profile and args.stack_mllm == "none":
            raise UsageError("--mllm-profile: needs an MLLM (--stack-mllm embedded or fake)")
        if args.mllm_replicas > 1 and args.stack_mllm == "none":
            raise UsageError("--mllm-replicas: needs an MLLM (--stack-mllm embedded or fake)")
    for flag in ("url", "rule_url", "mllm_url"):
        value = getattr(args, flag)
        for one in value if isinstance(value, list) else [value]:
            if one and not _http_url(one):
                raise UsageError(f"{_flag(flag)}: expected http://host:port, got {one!r}")
    if args.mllm_url is not None:
        given = [url.rstrip("/") for url in args.mllm_url]
        if len(set(given)) != len(given):
            raise UsageError(f"--mllm-url: a replica is given twice: {given}")
    return counts


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _http_url(url: str) -> bool:
    """Whether `url` is http:// with a host and, if it names one, a valid port."""
    try:
        parts = urlsplit(url)
        parts.port  # noqa: B018 - raises ValueError for a port that is not one
    except ValueError:
        return False
    return parts.scheme == "http" and bool(parts.hostname)


def _writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".loadtest-write-check"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"--out: cannot write to {out} ({exc.strerror or exc})") from None


def _beside(gateway: str, port: int) -> str:
    parts = urlsplit(gateway)
    return urlunsplit(("http", f"{parts.hostname}:{port}", "", "", ""))


def _reachable(url: str, flag: str, *, required: bool) -> bool:
    """GET url/readyz; a UsageError when `required` and it fails, else False."""
    import httpx

    try:
        status = httpx.get(url + "/readyz", timeout=3.0).status_code
    except httpx.HTTPError as exc:
        if required:
            raise UsageError(f"{flag}: {url} is not reachable ({type(exc).__name__})") from None
        return False
    if status != 200 and required:
        raise UsageError(f"{flag}: {url}/readyz answered {status} (not ready)")
    return status == 200


def _local_pid(url: str) -> int | None:
    from .procstat import listening_pid

    parts = urlsplit(url)
    if parts.hostname not in ("127.0.0.1", "localhost", "::1", "0.0.0.0"):
        return None
    return listening_pid(parts.port or 80)


def _machine() -> dict:
    from bench.machine import cpu_model

    load = os.getloadavg()
    return {"cpu": cpu_model(), "arch": platform.machine(), "cores": os.cpu_count(),
            "python": platform.python_version(), "platform": platform.platform(),
            "load_before": round(load[0], 2)}


def _detected_profiles(mllm_urls: list[str | None]) -> list[dict]:
    """`dual_aeb_profile_info` at the MLLM replicas' URLs (those that are a profile proxy),
    each profile once."""
    import httpx

    from .scrape import parse

    found: list[dict] = []
    for url in mllm_urls:
        if url is None:
            continue
        try:
            samples = parse(httpx.get(url + "/metrics", timeout=3.0).text)
        except (httpx.HTTPError, ValueError):
            continue
        found += [dict(labels) for (name, labels) in samples.values
                  if name == "dual_aeb_profile_info" and dict(labels) not in found]
    return found


class _Progress:
    """A tqdm bar on stderr, or nothing (--no-progress, or tqdm not installed)."""

    def __init__(self, enabled: bool, total: int, desc: str, unit: str) -> None:
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm
            except ImportError:
                return
            self.bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr,
                            mininterval=0.25, leave=True)

    def update(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self, **postfix: object) -> None:
        if self.bar is not None:
            if postfix:
                self.bar.set_postfix(postfix)
            self.bar.close()


def _run_count(n: int, args: argparse.Namespace, urls: dict, pids: dict, scenery, layouts,
               run_id: str, replicas: list[dict]) -> dict:
    import asyncio

    from .client import Load, clock, drive
    from .hoststat import calibrate, host_summary
    from .report import mllm_replicas
    from .scenes import CYCLE_S
    from .schedule import make_streams, send_times
    from .scrape import Target, Watcher
    from .stats import RunStats

    streams = make_streams(n, run_id, hazard_share=args.hazard_share, layouts=args.layouts,
                           cycle_s=CYCLE_S, seed=args.seed)
    load = Load(streams=streams, times=send_times(n, args.hz, args.warmup_s + args.duration,
                                                  args.arrivals, args.seed),
                layouts=layouts, budget_ms=args.budget_ms, warmup_s=args.warmup_s)
    stats, warmup = RunStats(args.budget_ms, KINDS), RunStats(args.budget_ms, KINDS)
    targets = [Target(name, urls.get(name), pids.get(name))
               for name in ("gateway", "rule", *(r["service"] for r in replicas))]
    targets += [Target(name, None, pids[name])  # the profile proxies' own share of CPU
                for name in profile_service_names(len(replicas)) if pids.get(name) is not None]
    targets.append(Target("loadtest", None, os.getpid(), children=False))
    progress = _Progress(not args.no_progress, load.requests, f"{n} streams", "req")

    async def main() -> tuple[dict, dict, list]:
        watcher = Watcher(targets, args.scrape_s)
        await watcher.warm_up()  # (its first scrape would stall the sends at the warm-up's end)
        start = clock() + 0.05
        sending = asyncio.create_task(drive(
            urls["gateway"], load, scenery, stats, warmup=warmup, start=start,
            timeout_s=args.timeout_s, on_done=progress.update))
        await asyncio.sleep(max(0.0, start + args.warmup_s - clock()))
        await watcher.start()  # the services' counters and CPU from the end of the warm-up
        try:
            client = await sending
        finally:
            services = await watcher.stop()
        return client, services, watcher.host

    speed_ms = calibrate()  # before the load: the machine's speed, idle stack and all
    try:
        client, services, host = _event_loop(main)
    finally:
        all_ = stats.kinds["all"]
        progress.close(late=all_.late, errors=sum(all_.errors.values()))
    return {"run_id": run_id, "streams": n, "hazard_streams": sum(s.kind == "hazard"
                                                                  for s in streams),
            "offered_rps": round(n * args.hz, 3),
            "requests": {"measured": int(sum((t >= args.warmup_s).sum() for t in load.times)),
                         "warmup": int(sum((t < args.warmup_s).sum() for t in load.times))},
            "stream_ids": f"lt-{run_id}-0 .. lt-{run_id}-{n - 1}", "client": client,
            "kinds": stats.summary(), "warmup": warmup.summary()["all"],
            "by_stream": _by_stream(streams, load.times, stats.by_stream, args),
            "services": services, "mllm_replicas": mllm_replicas(services, replicas),
            "host": host_summary(host, stats.late_at), "cpu_calibration_ms": speed_ms}


def _by_stream(streams: list, times: list, latencies_s: dict[str, list[float]],
               args: argparse.Namespace) -> list[dict]:
    """Each stream's tail (`stats.stream_tails`) with its kind and, for fixed arrivals, its
    phase in the period [ms] (where it sends, beside the others, every period)."""
    from .stats import stream_tails

    tails = stream_tails(latencies_s)
    period_ms = 1e3 / args.hz
    out = []
    for stream, sends in zip(streams, times, strict=True):
        phase = round(float(sends[0]) * 1e3 % period_ms, 3) \
            if args.arrivals == "fixed" and len(sends) else None
        out.append({"stream": stream.index, "kind": stream.kind, "phase_ms": phase,
                    **tails.get(stream.id, {"answers": 0, "p50": None, "p99": None,
                                            "max": None})})
    return out


def _event_loop(main):
    """Run the coroutine function `main` on uvloop where installed (timers and sockets
    cheaper than asyncio's own loop, so the client loads the CPU under test less)."""
    import asyncio

    try:
        import uvloop
    except ImportError:
        return asyncio.run(main())
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(main())


def _measure(args: argparse.Namespace, counts: list[int], urls: dict, pids: dict,
             target: dict, profile: dict | None) -> dict:
    import gc
    import time

    from .knee import find_knee
    from .scenes import CYCLE_S, Layout, build_scenery
    from .schedule import hazard_flags, new_run_id

    flags = hazard_flags(max(counts), args.hazard_share)
    per_kind = {KINDS[0]: sum(flags), KINDS[1]: len(flags) - sum(flags)}
    layouts = {kind: [Layout(kind, args.seed * 1000 + j)
                      for j in range(min(args.layouts, max(1, per_kind[kind])))]
               for kind in KINDS}
    all_layouts = [layout for kind in KINDS for layout in layouts[kind]]
    frames = len(all_layouts) * max(1, round(CYCLE_S * args.frame_hz))
    progress = _Progress(not args.no_progress, frames, "rendering frames", "frame")
    scenery = build_scenery(all_layouts, frame_size=args.frame_size, frame_hz=args.frame_hz,
                            on_frame=progress.update)
    progress.close()
    gc.collect()
    gc.freeze()  # the scenery and the code stay out of the collector's way during the runs
    base = new_run_id()
    machine = _machine()
    runs = []
    for i, n in enumerate(counts):
        if i:
            time.sleep(args.settle_s)
        runs.append(_run_count(n, args, urls, pids, scenery, layouts,
                               f"{base}-{n}" if len(counts) > 1 else base,
                               target["mllm_replicas"]))
    machine["load_after"] = round(os.getloadavg()[0], 2)
    machine["description"] = (f"{machine['cpu']}, {machine['arch']}, {machine['cores']} cores, "
                              f"Python {machine['python']}, load average "
                              f"{machine['load_before']:g} before, {machine['load_after']:g} "
                              "after")
    frame_bytes = [b for sizes in scenery.frame_bytes.values() for b in sizes]
    report = {
        "tool": PROG, "created": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine, "target": target, "profile": profile,
        "detected_profiles": [] if profile else _detected_profiles(
            [r["url"] for r in target["mllm_replicas"]]),
        "config": {"hz": args.hz, "duration_s": args.duration, "warmup_s": args.warmup_s,
                   "arrivals": args.arrivals,
                   "budget_ms": args.budget_ms, "hazard_share": args.hazard_share,
                   "counts": counts, "seed": args.seed, "frame_size": args.frame_size,
                   "frame_hz": args.frame_hz, "layouts": {k: len(v) for k, v in layouts.items()},
                   "frame_base64_bytes_mean": round(sum(frame_bytes) / len(frame_bytes)),
                   "timeout_s": args.timeout_s, "cycle_s": CYCLE_S},
        "runs": runs,
        "knee": find_knee({r["streams"]: r["kinds"]["all"] for r in runs}, args.budget_ms)
        if len(counts) > 1 else None,
    }
    return report


def _write(report: dict, out: Path) -> list[Path]:
    from .plot import plot_latency_vs_load
    from .report import render_json, render_markdown

    paths = [out / "report.json", out / "report.md"]
    paths[0].write_text(render_json(report))
    paths[1].write_text(render_markdown(report))
    paths.append(plot_latency_vs_load(report, out / "latency_vs_load.png"))
    return paths


def _summary_lines(report: dict) -> list[str]:
    lines = []
    if report["profile"]:
        lines.append(f"{PROG}: MLLM behind {report['profile']['label']}")
    for run in report["runs"]:
        s = run["kinds"]["all"]
        lat = s["latency_ms"]
        fmt = {k: "n/a" if lat[k] is None else f"{lat[k]:.2f}" for k in ("p50", "p99", "max")}
        lines.append(f"{PROG}: {run['streams']} streams ({run['offered_rps']:g} req/s): "
                     f"{lat['count']} answers, p50 {fmt['p50']} p99 {fmt['p99']} max "
                     f"{fmt['max']} ms, over budget {s['over_budget']}, late {s['late']}, "
                     f"errors {sum(s['errors'].values())}")
    if report["knee"] is not None:
        knee = report["knee"]["streams"]
        lines.append(f"{PROG}: knee: " + (f"{knee} streams" if knee else "no count held"))
    return lines


# what a run imports beyond the base install (module -> package): the histograms, the
# renderer's frames and the plot; checked before the run, not found missing after it
RUN_PACKAGES = {"hdrh": "hdrhistogram", "PIL": "pillow", "matplotlib": "matplotlib"}


def _check_packages() -> None:
    """UsageError naming every package of `RUN_PACKAGES` this environment lacks."""
    missing = [package for module, package in RUN_PACKAGES.items()
               if importlib.util.find_spec(module) is None]
    if missing:
        raise UsageError(f"needs {', '.join(missing)}: pip install 'dual-aeb[bench]' "
                         f"(or: pip install {' '.join(missing)})")


def run(args: argparse.Namespace) -> int:
    try:
        counts = _check(args)
        _check_packages()
        _writable(args.out)
        stack = None
        if args.start_stack:
            from .stack import start_stack

            try:
                stack = start_stack(args.out / "stack", mllm=args.stack_mllm,
                                    profile=args.mllm_profile,
                                    fake_delay_s=args.fake_mllm_delay_s,
                                    ready_timeout_s=args.ready_timeout_s,
                                    replicas=args.mllm_replicas,
                                    prepare_workers=args.prepare_workers,
                                    mllm_nice=args.mllm_nice,
                                    mllm_cpu_idle=args.mllm_cpu_idle)
            except (RuntimeError, TimeoutError) as exc:
                print(f"{PROG}: --start-stack: {exc}", file=sys.stderr)
                return 1
        try:
            if stack is not None:
                replicas = _replicas(list(stack.mllms) or [None],  # none: as unseen
                                     list(stack.mllm_upstreams) or [None])
                urls = {"gateway": stack.gateway, "rule": stack.rule,
                        **{r["service"]: r["url"] for r in replicas}}
                pids = {name: stack.pid(name) for name in stack.procs}
                target = {"gateway": stack.gateway, "rule": stack.rule,
                          "mllm": _joined(stack.mllms), "mllm_replicas": replicas,
                          "stack": "started by the load test on this machine",
                          "prepare_workers": args.prepare_workers,
                          "mllm_nice": args.mllm_nice,
                          "mllm_cpu_idle": args.mllm_cpu_idle,
                          "mllm_service": args.stack_mllm}
            else:
                urls, target = _external(args)
                pids = {name: _local_pid(url) for name, url in urls.items() if url}
            target["gateway_local"] = pids.get("gateway") is not None  # shares our CPU
            profile = None
            if args.mllm_profile:
                p = PROFILES[args.mllm_profile]
                profile = {"name": p.name, "device": p.device, "decision_s": p.decision_s,
                           "full_s": p.full_s, "label": p.label()}
            report = _measure(args, counts, urls, pids, target, profile)
        finally:
            if stack is not None:
                stack.stop()
    except UsageError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    paths = _write(report, args.out)
    for line in _summary_lines(report):
        print(line)
    print(f"{PROG}: wrote " + ", ".join(str(p) for p in paths))
    return 0


def _joined(urls: list[str | None] | tuple[str, ...]) -> str | None:
    """The report's `target.mllm`: the one replica's URL (as with one MLLM), several
    comma-separated (as the gateway's DUAL_AEB_GATEWAY_MLLM_URLS takes them), or None."""
    given = [url for url in urls if url]
    return ",".join(given) if given else None


def _replicas(services: list[str | None], gateway_urls: list[str | None]) -> list[dict]:
    """One entry per MLLM replica, in the gateway's order: its report name (`mllm` alone,
    else `mllm-i`), the gateway's name for it (`mllm-i`), the URL scraped and the URL the
    gateway calls (a profile proxy in front of it, or the service itself)."""
    from gateway.replicas import replica_name

    from .stack import mllm_service_names

    names = mllm_service_names(len(services))
    return [{"name": replica_name(i), "service": names[i], "url": url,
             "gateway_url": gateway_urls[i]}
            for i, url in enumerate(services)]


def _watched(url: str, service: str, flag: str, *, required: bool) -> str | None:
    """`url` if a service answers there, else None (said on stderr; an error if required)."""
    if _reachable(url, flag, required=required):
        return url
    print(f"{PROG}: no {service} service at {url} (not watched; give {flag})", file=sys.stderr)
    return None


def _external(args: argparse.Namespace) -> tuple[dict, dict]:
    """URLs of services someone else started; the gateway must answer, the others are
    watched when they do (an explicit URL that does not is an error). Several
    `--mllm-url`: each an MLLM replica, all required."""
    gateway = (args.url or DEFAULT_GATEWAY).rstrip("/")
    _reachable(gateway, "--url", required=True)
    urls = {"gateway": gateway}
    rule = (args.rule_url or _beside(gateway, RULE_PORT)).rstrip("/")
    urls["rule"] = _watched(rule, "rule", "--rule-url", required=args.rule_url is not None)
    given = [url.rstrip("/") for url in args.mllm_url or [] if url]
    mllms = [_watched(url, "mllm", "--mllm-url", required=bool(given))
             for url in given or [_beside(gateway, MLLM_PORT)]]
    replicas = _replicas(mllms, mllms)
    urls.update({r["service"]: r["url"] for r in replicas})
    target = {"gateway": gateway, "rule": urls["rule"], "mllm": _joined(mllms),
              "mllm_replicas": replicas, "stack": "external",
              "mllm_service": "external" if any(mllms) else "none seen"}
    return urls, target
