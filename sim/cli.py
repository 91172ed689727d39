"""Run the closed-loop scenario suites and write DIR/report.json and DIR/report.md.

    dual-aeb sim run --suite ncap --config rule --out runs/ncap-rule
    dual-aeb sim run --suite all --config dual --gateway-url http://127.0.0.1:8100 --out runs/x

Without --gateway-url the decisions are made in-process by the same code: the gateway's own
DecideService on the simulated clock, with the rule library and the MLLM runner as its
clients (`sim.dual`); with it, every decision goes to the live gateway over HTTP
(`dual-aeb up`), carrying the rendered frame when the config uses the MLLM.
"""

from __future__ import annotations

import argparse

__all__ = ["add_arguments", "run"]

CONFIGS = ("none", "rule", "mllm", "dual")
PAPER_A100_LATENCY_S = 0.68  # [s] (sim.dual's; repeated so that the parser imports nothing)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", choices=("ncap", "paper", "free", "all"), default="ncap")
    parser.add_argument("--config", choices=CONFIGS, default="rule",
                        help="none: the AD stack alone; rule: + rule AEB; mllm: + MLLM alone; "
                        "dual: rule + MLLM arbitrated")
    parser.add_argument("--gateway-url", default=None,
                        help="decide over HTTP at this gateway (POST /v1/decide); default: "
                        "in-process")
    parser.add_argument("--mllm-interval", "--mllm-interval-s", dest="mllm_interval",
                        type=float, default=None,
                        help="[s] MLLM trigger interval in-process (the paper's 0.5 / 2.5 / 5 "
                        "ablation; default: the gateway's mllm_interval_s, 2.5); "
                        "--mllm-interval-s, the gateway's name, is the same flag; over HTTP "
                        "the gateway's own setting applies")
    parser.add_argument("--mllm-latency", type=float, default=PAPER_A100_LATENCY_S,
                        help="[s] simulated MLLM latency in-process: a call's verdict is ready "
                        "this long after it on the simulated clock (default: the paper's A100 "
                        "decision-only latency; 0: at once, within the request)")
    parser.add_argument("--mllm-mode", choices=("signal", "decision", "full"),
                        default=None, help="in-process MLLM mode (default: the gateway's "
                        "mllm_mode, decision)")
    parser.add_argument("--hard-brake-floor", "--hard-brake-floor-s", dest="hard_brake_floor",
                        type=float, default=None,
                        help="[s] in-process arbitration's safety floor (default: the gateway's "
                        "hard_brake_floor_s, 0: none, the paper's behaviour); "
                        "--hard-brake-floor-s, the gateway's name, is the same flag")
    parser.add_argument("--brake-threshold", type=float, default=None,
                        help="in-process: the MLLM brakes when its braking head reaches this "
                        "(default: the gateway's brake_threshold, 0.5)")
    parser.add_argument("--decision-log", default=None,
                        help="in-process: write the gateway's decision log (JSON lines) here")
    parser.add_argument("--model", default=None,
                        help="MLLM model dir (default: the service's default model)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--full-sweep", action="store_true",
                        help="the protocols' full grids (5 km/h steps, all overlaps)")
    parser.add_argument("--filter", default=None, help="only scenarios whose name contains this")
    parser.add_argument("--decision-hz", type=float, default=10.0)
    parser.add_argument("--frame-size", type=int, default=384, help="[px] square frames")
    parser.add_argument("--budget-ms", type=float, default=None,
                        help="[ms] per-request budget sent to the gateway (in-process: the "
                        "gateway's budget_ms, 50)")
    parser.add_argument("--realtime", action="store_true",
                        help="pace the simulation to the wall clock (use with --gateway-url and "
                        "an MLLM: otherwise its latency is compressed)")
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--no-progress", action="store_true")


def in_process_settings(args: argparse.Namespace):
    """The gateway's settings for an in-process run: its defaults and environment, then
    the flags that map onto them."""
    from .dual import sim_settings

    given = {"mllm_interval_s": args.mllm_interval, "mllm_mode": args.mllm_mode,
             "hard_brake_floor_s": args.hard_brake_floor, "brake_threshold": args.brake_threshold,
             "budget_ms": args.budget_ms, "log_path": args.decision_log}
    return sim_settings(**{k: v for k, v in given.items() if v is not None})


def make_decider(args: argparse.Namespace):
    """The decider for a configuration (None for `none`)."""
    if args.config == "none":
        return None
    if args.gateway_url:
        if args.config == "mllm":
            raise SystemExit("--config mllm runs in-process only: the gateway always "
                             "arbitrates with the rule decision (use --config dual)")
        from .deciders import HttpDecider
        return HttpDecider(args.gateway_url, with_frames=args.config == "dual",
                           name=args.config, budget_ms=args.budget_ms)
    if args.config == "rule":
        from .deciders import RuleDecider
        return RuleDecider()
    from .dual import DualDecider, InProcessMllm
    settings = in_process_settings(args)
    return DualDecider(InProcessMllm(args.model), settings=settings,
                       mllm_latency_s=args.mllm_latency, mllm_only=args.config == "mllm")


def run(args: argparse.Namespace) -> int:
    import time

    from tqdm import tqdm

    from .metrics import scenario_metrics
    from .report import write_report
    from .runner import RunnerConfig, run_scenario
    from .scenarios import suite

    scenarios = suite(args.suite, seed=args.seed, full=args.full_sweep)
    if args.filter:
        scenarios = [s for s in scenarios if args.filter in s.name]
    if not scenarios:
        print("no scenario matches")
        return 2
    decider = make_decider(args)
    cfg = RunnerConfig(decision_hz=args.decision_hz, frame_width=args.frame_size,
                       frame_height=args.frame_size, realtime=args.realtime)
    rows, logs = [], []
    t0 = time.perf_counter()
    try:
        for sc in tqdm(scenarios, desc=f"{args.suite}/{args.config}", unit="scenario",
                       disable=args.no_progress):
            log = run_scenario(sc, decider, cfg, args.config)
            rows.append(scenario_metrics(log))
            logs.append(log)
    finally:
        if decider is not None:
            decider.close()
    settings = getattr(decider, "settings", None)  # the in-process gateway's
    meta = {"decider": ("http " + args.gateway_url) if args.gateway_url and decider
            else "in-process",
            "mllm_interval_s": settings.mllm_interval_s if settings else args.mllm_interval,
            "mllm_latency_s": args.mllm_latency,
            "mllm_mode": settings.mllm_mode.value if settings else args.mllm_mode,
            "brake_threshold": settings.arbitration.brake_threshold if settings else None,
            "hard_brake_floor_s": settings.arbitration.hard_brake_floor_s if settings else None,
            "seed": args.seed,
            "decision_hz": args.decision_hz, "realtime": args.realtime,
            "wall_s": round(time.perf_counter() - t0, 2)}
    report = write_report(args.out, rows, logs, suite=args.suite, config=args.config,
                          meta=meta, plots=not args.no_plots)
    s = report["summary"]
    print(f"{args.suite}/{args.config}: {s['scenarios']} scenarios, collision rate "
          f"{s['collision_rate']:.3f}, success rate {s['success_rate']:.3f}, driving score "
          f"{s['driving_score']:.2f}, needless brakes {s['needless_brakes']} "
          f"(hazard-free {s['needless_brakes_hazard_free']}), needless warnings "
          f"{s['needless_warnings']} (hazard-free {s['needless_warnings_hazard_free']}) "
          f"-> {args.out}/report.md")
    return 0
