"""Paired rule-core comparison: this checkout's core against a baseline, in one process.

    python -m bench.rule_core_paired [--baseline-rev HEAD | --baseline-path DIR]
                                     [--agents 100] [--seeds 8] [--rounds 300] [--calls 10]
                                     [--loadtest-steps 100] [--pause-ms 0]
                                     [--new-config JSON] [--max-ratio R]

The baseline is `services/rule_aeb/` at a git revision, extracted with `git show REV:path`
into a temporary package (the revision's `proto/scene.py` comes along as the package's
`_rev_scene` module, for a core that imports helpers from it), or `--baseline-path`, a
directory that is such a package. Both cores assess the same validated scenes in the same
process: `bench.scenes.road_scene(agents, seed)` for seeds 0 .. seeds - 1, once with a
6-point prediction on half the agents and once without, and the load test's scenes
(`bench.scenes.loadtest_scenes`: its hazard and clear layouts over their cycle, and copies
of the hazard ones with every agent's pose, speed and yaw rate perturbed, which bring
contacts at any step and turning agents). Each round times `--calls` calls of one core,
then of the other, cycling through a case's scenes; `--pause-ms` sleeps before each call
(its cost after the CPU idled). The order swaps every round, so that both cores see the
same moments of a shared, noisy machine. Per case the table gives
each core's median call time over all rounds, their ratio (this core / baseline), and the
median and quartiles of the per-round ratios of medians.

Before timing, both cores assess every scene and must decide identically (the whole
`RuleDecision` but `compute_ms`); the bench stops otherwise. `--new-config` passes this
core a `RuleConfig` (JSON) when it has a setting the baseline lacks and the scenes reach it.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from bench.machine import machine
from bench.scenes import loadtest_scenes, road_scene
from proto import RuleDecision, Scene
from services.rule_aeb import RuleConfig
from services.rule_aeb.decide import assess

__all__ = ["baseline_from_path", "baseline_from_rev", "main"]

REPO = Path(__file__).resolve().parents[1]
CORE_DIR = "services/rule_aeb"
Assess = Callable[[Scene], RuleDecision]


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True,
                          text=True).stdout


def _import_assess(package_dir: Path) -> Assess:
    """`assess` of the package in `package_dir` (imported by its directory name)."""
    sys.path.insert(0, str(package_dir.parent))
    try:
        module = importlib.import_module(f"{package_dir.name}.decide")
    finally:
        sys.path.remove(str(package_dir.parent))
    return module.assess


def baseline_from_path(package_dir: Path) -> Assess:
    return _import_assess(package_dir.resolve())


@contextmanager
def baseline_from_rev(rev: str) -> Iterator[tuple[Assess, str]]:
    """The core at `rev` as a temporary package, and a line naming the revision."""
    sha = _git("rev-parse", "--verify", f"{rev}^{{commit}}").strip()
    with tempfile.TemporaryDirectory(prefix="rule_core_") as tmp:
        package = Path(tmp) / f"rule_core_{sha[:12]}"
        package.mkdir()
        for path in _git("ls-tree", "--name-only", sha, f"{CORE_DIR}/").split():
            if path.endswith(".py"):
                source = _git("show", f"{sha}:{path}")
                # helpers the revision's core read from its own proto.scene
                source = source.replace("from proto.scene import", "from ._rev_scene import")
                (package / Path(path).name).write_text(source)
        scene_source = _git("show", f"{sha}:proto/scene.py")
        # the revision's proto.scene, importing its siblings from this checkout's proto
        scene_source = re.sub(r"^from \.(\w+) import", r"from proto.\1 import", scene_source,
                              flags=re.MULTILINE)
        (package / "_rev_scene.py").write_text(scene_source)
        subject = _git("log", "-1", "--format=%h %s", sha).strip()
        yield _import_assess(package), subject


def _decision(decision: RuleDecision) -> dict:
    return decision.model_dump(exclude={"compute_ms"})


def check_same_decisions(cases: dict[str, list[Scene]], baseline: Assess, current: Assess
                         ) -> None:
    for case, scenes in cases.items():
        for i, scene in enumerate(scenes):
            old, new = _decision(baseline(scene)), _decision(current(scene))
            if old != new:
                raise SystemExit(f"decisions differ on {case}, seed {i}:\n  baseline {old}\n"
                                 f"  current  {new}")


def _time_calls(work: Assess, scenes: list[Scene], calls: int, start: int,
                pause_s: float = 0.0) -> list[float]:
    """[s] per call, `calls` calls cycling through `scenes` from index `start`, each after
    sleeping `pause_s` (none at 0)."""
    samples = []
    clock = time.perf_counter
    for k in range(start, start + calls):
        scene = scenes[k % len(scenes)]
        if pause_s:
            time.sleep(pause_s)
        t0 = clock()
        work(scene)
        samples.append(clock() - t0)
    return samples


def paired(cases: dict[str, list[Scene]], baseline: Assess, current: Assess, rounds: int,
           calls: int, pause_s: float = 0.0) -> dict[str, dict[str, list]]:
    """Per case: every call's time per core, and each round's ratio of medians."""
    cores = {"baseline": baseline, "current": current}
    results = {case: {"baseline": [], "current": [], "ratios": []} for case in cases}
    for scenes in cases.values():  # warm both: first calls, lru caches
        for work in cores.values():
            _time_calls(work, scenes, 20 * len(scenes), 0)
    gc.collect()
    gc.disable()
    try:
        for r in range(rounds):
            order = ("baseline", "current") if r % 2 == 0 else ("current", "baseline")
            for case, scenes in cases.items():
                medians = {}
                for name in order:
                    samples = _time_calls(cores[name], scenes, calls, r * calls, pause_s)
                    results[case][name] += samples
                    medians[name] = statistics.median(samples)
                results[case]["ratios"].append(medians["current"] / medians["baseline"])
            if r % 20 == 19:
                gc.collect()  # outside any timed call
    finally:
        gc.enable()
    return results


@contextmanager
def _baseline(args: argparse.Namespace) -> Iterator[tuple[Assess, str]]:
    """The baseline core and a line naming it."""
    if args.baseline_path is not None:
        yield baseline_from_path(args.baseline_path), str(args.baseline_path)
        return
    with baseline_from_rev(args.baseline_rev) as (baseline, subject):
        yield baseline, f"{args.baseline_rev} ({subject})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--baseline-rev", default="HEAD",
                        help="git revision whose services/rule_aeb is the baseline")
    source.add_argument("--baseline-path", type=Path, default=None,
                        help="a directory that is an importable copy of the baseline core")
    parser.add_argument("--agents", type=int, default=100)
    parser.add_argument("--seeds", type=int, default=8, help="scenes per case")
    parser.add_argument("--rounds", type=int, default=300)
    parser.add_argument("--calls", type=int, default=10, help="calls per core per round")
    parser.add_argument("--loadtest-steps", type=int, default=100,
                        help="scenes per load-test layout over its cycle")
    parser.add_argument("--pause-ms", type=float, default=0.0,
                        help="sleep this long before each timed call: the cost of a call "
                        "after the CPU idled or ran something else, as between a "
                        "deployment's requests (0: calls back to back)")
    parser.add_argument("--new-config", default=None,
                        help="RuleConfig JSON for this checkout's core (default: its defaults)")
    parser.add_argument("--max-ratio", type=float, default=None,
                        help="exit 1 when a case's ratio of medians exceeds this")
    args = parser.parse_args(argv)

    config = RuleConfig.model_validate_json(args.new_config) if args.new_config else None

    def current(scene: Scene) -> RuleDecision:
        return assess(scene, config)

    cases = {f"{args.agents} agents, predictions on half":
             [road_scene(args.agents, seed=s, predictions=True) for s in range(args.seeds)],
             f"{args.agents} agents, no predictions":
             [road_scene(args.agents, seed=s, predictions=False) for s in range(args.seeds)],
             **loadtest_scenes(args.loadtest_steps)}

    with _baseline(args) as (baseline, label):
        check_same_decisions(cases, baseline, current)
        load_before = os.getloadavg()[0]
        results = paired(cases, baseline, current, args.rounds, args.calls,
                         args.pause_ms / 1e3)
        load_after = os.getloadavg()[0]

    print(f"Paired rule core: current checkout / baseline {label}; {machine()}, numpy "
          f"{np.__version__}; load average {load_before:.1f} -> {load_after:.1f}; "
          f"{args.rounds} rounds x {args.calls} calls per core and case, alternating, "
          f"{'back to back' if not args.pause_ms else f'each after a {args.pause_ms:g} ms sleep'}; "
          f"decisions identical on all {sum(map(len, cases.values()))} scenes")
    print()
    print("| case | baseline p50 (ms) | current p50 (ms) | ratio | per-round ratio median "
          "[quartiles] |")
    print("|---|---:|---:|---:|---:|")
    worst = 0.0
    for case, result in results.items():
        old, new = (1e3 * float(np.median(result[k])) for k in ("baseline", "current"))
        q1, q2, q3 = np.percentile(result["ratios"], [25, 50, 75])
        worst = max(worst, new / old)
        print(f"| {case} | {old:.3f} | {new:.3f} | {new / old:.3f} | {q2:.3f} "
              f"[{q1:.3f}, {q3:.3f}] |")
    if args.max_ratio is not None and worst > args.max_ratio:
        print(f"\nratio {worst:.3f} above --max-ratio {args.max_ratio}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
