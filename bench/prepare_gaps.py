"""What a prepare worker's body costs when bodies do not come back to back.

    python -m bench.prepare_gaps [--steps 20] [--rounds 6] [--gaps-ms 0,0.5,2,10] [--repeats 2]

The load test's request bodies (`bench.request_cost`'s: a hazard and a clear layout, `--steps`
scene steps each) go through `gateway.prepare.prepare` (validation, digest, rule decision)
one after another in this process, with a gap before each body: none (back to back, as in a
hot loop), a sleep (the worker waiting on its socket, as it does under load between
bodies), or a spin in Python for the same time (the CPU held, nothing else scheduled on
it). Each body is timed in this thread's CPU time (`time.thread_time`), so what the gap
itself takes is not counted, only how much slower the next body runs after it: state of
the caches and predictors that the gap let go. Gaps alternate within each repeat, so a
drift of the machine's speed reaches every row alike.
"""

from __future__ import annotations

import argparse
import gc
import time
from collections.abc import Callable

from bench.machine import machine
from bench.request_cost import KINDS, _bodies

__all__ = ["main", "spin"]


def spin(seconds: float) -> None:
    """Hold the CPU in Python for `seconds`."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _cost_us(bodies: list[bytes], prepare_one: Callable[[bytes], object], rounds: int,
             gap_s: float, wait: Callable[[float], None]) -> float:
    """[us] mean CPU time of one body, each after a gap of `gap_s` spent in `wait`."""
    total, count = 0.0, 0
    for _ in range(rounds):
        for body in bodies:
            if gap_s:
                wait(gap_s)
            start = time.thread_time()
            prepare_one(body)
            total += time.thread_time() - start
            count += 1
    return total / count * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.prepare_gaps", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20, help="scene steps per layout kind")
    parser.add_argument("--rounds", type=int, default=6, help="passes over the bodies a cell")
    parser.add_argument("--gaps-ms", default="0,0.5,2,10", help="gaps before each body [ms]")
    parser.add_argument("--repeats", type=int, default=2, help="times each row is measured")
    args = parser.parse_args(argv)

    from gateway.clients import LocalRuleClient
    from gateway.prepare import prepare
    from proto import Limits

    decide = LocalRuleClient.from_environment().assess_now
    limits = Limits()
    bodies = [b for kind in KINDS for b in _bodies(kind, args.steps)]

    def prepare_one(body: bytes) -> object:
        return prepare(body, limits=limits, assess=decide, digest=True)

    for body in bodies:  # imports, caches of the rule core
        prepare_one(body)
    gc.freeze()
    gaps = [float(g) / 1e3 for g in args.gaps_ms.split(",")]
    rows = [("back to back", 0.0, time.sleep)] + [
        (f"{how} {gap * 1e3:g} ms", gap, wait) for gap in gaps if gap
        for how, wait in (("sleep", time.sleep), ("spin", spin))]
    results: dict[str, list[float]] = {name: [] for name, _, _ in rows}
    for _ in range(args.repeats):
        for name, gap, wait in rows:
            results[name].append(_cost_us(bodies, prepare_one, args.rounds, gap, wait))
    base = min(results["back to back"])
    print(f"# CPU time of one prepared body after a gap ({len(bodies)} bodies x "
          f"{args.rounds} rounds a cell; {machine()})")
    print("| before each body | CPU us a body (each repeat) | against back to back |")
    print("|---|---|---:|")
    for name, _, _ in rows:
        cells = ", ".join(f"{v:.0f}" for v in results[name])
        print(f"| {name} | {cells} | {min(results[name]) / base:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
